//! The documentation's links, checked by reading it: in README.md, docs/*.md and the root's
//! other *.md files every relative link `[..](path)` / `[..](path#anchor)` names an existing
//! file (relative to the file it is in) and every `#anchor` a heading of its target, by
//! GitHub's slug rule; README.md links every docs/*.md and stays short (at most 260 lines).
//! Text inside fenced blocks and code spans is not markdown, so it is not read for links.
//! Images are checked as files (`docs/demo.png`, the README's figure, is there).

use std::collections::BTreeSet;
use std::path::{Component, Path, PathBuf};

/// README.md's hard limit: a newcomer's page, the rest is in docs/.
const README_MAX_LINES: usize = 260;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The `*.md` files of a folder, sorted.
fn md_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "md"))
        .collect();
    files.sort();
    files
}

/// The files checked: the root's *.md (README.md among them) and docs/*.md.
fn checked_files() -> Vec<PathBuf> {
    let mut files = md_files(&root());
    files.extend(md_files(&root().join("docs")));
    files
}

/// A path relative to the repository, for messages.
fn shown(p: &Path) -> String {
    p.strip_prefix(root()).unwrap_or(p).display().to_string()
}

/// Whether a line opens or closes a fenced block (```` ``` ```` or `~~~`, up to three spaces in).
fn is_fence(line: &str) -> bool {
    let indent = line.len() - line.trim_start_matches(' ').len();
    let t = line.trim_start_matches(' ');
    indent <= 3 && (t.starts_with("```") || t.starts_with("~~~"))
}

/// The text with every line of a fenced block (fences included) blanked, so line numbers stay.
fn without_fenced_blocks(text: &str) -> String {
    let mut inside = false;
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        if is_fence(line) {
            inside = !inside;
        } else if !inside {
            out.push_str(line);
        }
        out.push('\n');
    }
    out
}

/// A link found in a markdown file: where, its target as written, and whether it is an image.
#[derive(Debug)]
struct Link {
    line: usize,
    target: String,
    image: bool,
}

/// The inline links `[text](target)` and images `![alt](target)` of a markdown text, outside
/// fenced blocks and code spans (which may run over several lines, as the link text may).
fn links(text: &str) -> Vec<Link> {
    let prose = without_fenced_blocks(text);
    let chars: Vec<char> = prose.chars().collect();
    let mut found = vec![];
    // Open brackets: (position, line, preceded by '!').
    let mut open: Vec<(usize, bool)> = vec![];
    let mut line = 1;
    let mut i = 0;
    while i < chars.len() {
        match chars[i] {
            '\n' => line += 1,
            '\\' => {
                // An escaped character is text.
                if chars.get(i + 1) == Some(&'\n') {
                    line += 1;
                }
                i += 1;
            }
            '`' => {
                // A code span: a run of n backticks up to the next run of exactly n.
                let n = chars[i..].iter().take_while(|&&c| c == '`').count();
                let mut j = i + n;
                let mut close = None;
                while j < chars.len() {
                    let m = chars[j..].iter().take_while(|&&c| c == '`').count();
                    if m == n {
                        close = Some(j);
                        break;
                    }
                    j += m.max(1);
                }
                if let Some(c) = close {
                    line += chars[i..c].iter().filter(|&&ch| ch == '\n').count();
                    i = c + n;
                    continue;
                }
                i += n;
                continue;
            }
            '[' => open.push((line, i > 0 && chars[i - 1] == '!')),
            ']' => {
                let Some((_, image)) = open.pop() else {
                    i += 1;
                    continue;
                };
                if chars.get(i + 1) == Some(&'(') {
                    // The target, up to its closing parenthesis (balanced ones allowed) or
                    // a title after a space.
                    let mut depth = 0;
                    let mut j = i + 2;
                    let mut target = String::new();
                    while j < chars.len() {
                        let c = chars[j];
                        if c == '(' {
                            depth += 1;
                        } else if c == ')' {
                            if depth == 0 {
                                break;
                            }
                            depth -= 1;
                        }
                        target.push(c);
                        j += 1;
                    }
                    let target = target.split_whitespace().next().unwrap_or("").to_string();
                    found.push(Link {
                        line,
                        target: target.trim_matches(['<', '>']).to_string(),
                        image,
                    });
                    open.clear();
                }
            }
            _ => {}
        }
        i += 1;
    }
    found
}

/// GitHub's anchor for a heading: lowercase, spaces to `-`, punctuation other than `-` and
/// `_` dropped (letters and digits of any script stay).
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter_map(|c| match c {
            ' ' => Some('-'),
            '-' | '_' => Some(c),
            c if c.is_alphanumeric() => Some(c),
            _ => None,
        })
        .collect()
}

/// The anchors of a markdown file's headings (`#` … `######`), outside fenced blocks; a
/// repeated heading gets `-1`, `-2`, … as on GitHub.
fn anchors(text: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    for line in without_fenced_blocks(text).lines() {
        let t = line.trim_start_matches(' ');
        if line.len() - t.len() > 3 {
            continue;
        }
        let hashes = t.chars().take_while(|&c| c == '#').count();
        if !(1..=6).contains(&hashes) {
            continue;
        }
        let rest = &t[hashes..];
        if !(rest.is_empty() || rest.starts_with(' ')) {
            continue;
        }
        let base = slug(rest.trim().trim_end_matches('#'));
        let mut anchor = base.clone();
        let mut n = 0;
        while seen.contains(&anchor) {
            n += 1;
            anchor = format!("{base}-{n}");
        }
        seen.insert(anchor);
    }
    seen
}

/// Whether a target leaves the repository (a URL, a mail address).
fn external(target: &str) -> bool {
    target.contains("://") || target.starts_with("mailto:")
}

/// `dir/target` with `.` and `..` resolved, without touching the file system.
fn resolve(dir: &Path, target: &str) -> PathBuf {
    let mut out = PathBuf::new();
    for c in dir.join(target).components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            c => out.push(c),
        }
    }
    out
}

/// Every problem with one file's links, one line each: file, line, link and what is wrong.
fn link_problems(file: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    let dir = file.parent().unwrap();
    let mut problems = vec![];
    for l in links(&text) {
        if external(&l.target) {
            continue;
        }
        let at = format!("{}:{}: link ({})", shown(file), l.line, l.target);
        let (path, anchor) = match l.target.split_once('#') {
            Some((p, a)) => (p, Some(a)),
            None => (l.target.as_str(), None),
        };
        if path.is_empty() && anchor.is_none() {
            problems.push(format!("{at}: empty target"));
            continue;
        }
        let target = if path.is_empty() {
            file.to_path_buf()
        } else {
            resolve(dir, path)
        };
        if !target.exists() {
            problems.push(format!("{at}: {} does not exist", shown(&target)));
            continue;
        }
        let Some(anchor) = anchor else { continue };
        if target.extension().is_none_or(|x| x != "md") {
            problems.push(format!(
                "{at}: an anchor into {}, which is not markdown",
                shown(&target)
            ));
            continue;
        }
        let there = anchors(&std::fs::read_to_string(&target).unwrap());
        if !there.contains(anchor) {
            problems.push(format!(
                "{at}: {} has no heading #{anchor} (its anchors: {})",
                shown(&target),
                there.iter().cloned().collect::<Vec<_>>().join(", ")
            ));
        }
    }
    problems
}

#[test]
fn headings_become_githubs_anchors() {
    assert_eq!(slug("Two machines"), "two-machines");
    assert_eq!(
        slug("The slave loop on a stage it was not tuned on (`teleop stability --slave`)"),
        "the-slave-loop-on-a-stage-it-was-not-tuned-on-teleop-stability---slave"
    );
    assert_eq!(
        slug("Hardware-in-the-loop (the `udp` driver)"),
        "hardware-in-the-loop-the-udp-driver"
    );
    assert_eq!(
        slug("Page faults in the loops (2026-12-18, 16:05)"),
        "page-faults-in-the-loops-2026-12-18-1605"
    );
    assert_eq!(slug("A Bouc–Wen stage: µ_x"), "a-boucwen-stage-µ_x");
    let a = anchors("# A\n\n```sh\n# not a heading\n```\n## A\n#nope\n    # code\n### B ###\n");
    let want: BTreeSet<String> = ["a", "a-1", "b"].iter().map(|s| s.to_string()).collect();
    assert_eq!(a, want);
}

#[test]
fn links_are_read_outside_code_and_across_lines() {
    let text = "See [a](x.md) and `[b](not-a-link.md)`, ![fig](f.png),\n\
                [a long\ntext](y.md#z) ``code `[c](no.md)` still code``\n\
                ```sh\n[d](fenced.md)\n```\n[e](<z.md>) [f](http://example.com)";
    let got: Vec<(usize, String, bool)> = links(text)
        .into_iter()
        .map(|l| (l.line, l.target, l.image))
        .collect();
    let want = [
        (1, "x.md", false),
        (1, "f.png", true),
        (3, "y.md#z", false),
        (7, "z.md", false),
        (7, "http://example.com", false),
    ];
    let want: Vec<(usize, String, bool)> = want
        .iter()
        .map(|&(n, t, i)| (n, t.to_string(), i))
        .collect();
    assert_eq!(got, want);
}

#[test]
fn every_relative_link_names_a_file_and_a_heading_there() {
    let files = checked_files();
    assert!(
        files.iter().any(|f| f.ends_with("README.md")),
        "README.md not found in {}",
        root().display()
    );
    let problems: Vec<String> = files.iter().flat_map(|f| link_problems(f)).collect();
    assert!(
        problems.is_empty(),
        "{} broken link(s):\n{}",
        problems.len(),
        problems.join("\n")
    );
}

#[test]
fn every_docs_file_is_linked_from_the_readme() {
    let readme = root().join("README.md");
    let text = std::fs::read_to_string(&readme).unwrap();
    let linked: BTreeSet<PathBuf> = links(&text)
        .iter()
        .filter(|l| !l.image && !external(&l.target))
        .map(|l| resolve(&root(), l.target.split('#').next().unwrap()))
        .collect();
    let docs = md_files(&root().join("docs"));
    assert!(!docs.is_empty(), "docs/ holds no *.md file");
    let missing: Vec<String> = docs
        .iter()
        .filter(|d| !linked.contains(*d))
        .map(|d| shown(d))
        .collect();
    assert!(
        missing.is_empty(),
        "README.md links none of: {} (add each to its \"Where to read on\" list)",
        missing.join(", ")
    );
}

#[test]
fn the_readme_stays_short() {
    let text = std::fs::read_to_string(root().join("README.md")).unwrap();
    let n = text.lines().count();
    assert!(
        n <= README_MAX_LINES,
        "README.md: {n} lines, more than {README_MAX_LINES}: move a section to docs/ and link it"
    );
}
