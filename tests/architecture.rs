//! The module rules of ARCHITECTURE.md, checked by reading the sources: `teleop-common`'s
//! modules import only modules of lower layers (so the controllers, the hysteresis model and
//! the stability analysis know neither the configuration nor the simulated plant), and the two
//! node crates do not know each other.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// `teleop-common`'s modules by layer, lowest first (ARCHITECTURE.md, "Rules").
const LAYERS: &[&[&str]] = &[
    &[
        "checks",
        "delay",
        "exit",
        "filters",
        "histogram",
        "nnls",
        "pair",
        "signals",
        "table",
    ],
    &[
        "hysteresis",
        "engage",
        "stability",
        "protocol",
        "hil_packet",
        "metrics",
    ],
    &["controller", "plant"],
    &["driver", "stage_records", "recording"],
    &["side", "stage_identification", "calibration"],
    &["config"],
    &["sim"],
];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Source text without `//` comments (doc comments name other modules freely).
fn code(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The top-level modules of the crate a source text names through `crate::…`, including
/// grouped imports (`use crate::{a, b::c}`).
fn crate_refs(text: &str) -> BTreeSet<String> {
    let mut refs = BTreeSet::new();
    let ident = |s: &str| -> String {
        s.trim()
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    for (i, _) in text.match_indices("crate::") {
        let rest = &text[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 0;
            let mut part = String::new();
            for c in group.chars() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        refs.insert(ident(&part));
                        part.clear();
                        continue;
                    }
                    _ => {}
                }
                part.push(c);
            }
            refs.insert(ident(&part));
        } else {
            refs.insert(ident(rest));
        }
    }
    refs.retain(|r| !r.is_empty());
    refs
}

/// Module → the crate modules it names.
fn common_graph() -> BTreeMap<String, BTreeSet<String>> {
    let src = root().join("common/src");
    let mut files = vec![];
    rust_files(&src, &mut files);
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(&src).unwrap();
        let first = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let module = first.trim_end_matches(".rs").to_string();
        if module == "lib" {
            continue;
        }
        let mut refs = crate_refs(&code(&f));
        refs.remove(&module);
        graph.entry(module).or_default().extend(refs);
    }
    graph
}

fn layer_of(module: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&module))
}

#[test]
fn common_modules_import_only_lower_layers() {
    let graph = common_graph();
    for (module, refs) in &graph {
        let layer = layer_of(module)
            .unwrap_or_else(|| panic!("common/src/{module} is in no layer of ARCHITECTURE.md"));
        for r in refs {
            let to = layer_of(r).unwrap_or_else(|| panic!("{module} names unknown module {r}"));
            assert!(
                to < layer,
                "{module} (layer {layer}) imports {r} (layer {to}): only lower layers may be imported"
            );
        }
    }
    let listed: BTreeSet<&str> = LAYERS.iter().flat_map(|l| l.iter().copied()).collect();
    for m in listed {
        assert!(
            graph.contains_key(m),
            "ARCHITECTURE.md lists {m}, which is gone"
        );
    }
}

#[test]
fn control_model_and_analysis_know_neither_the_config_nor_the_plant() {
    let graph = common_graph();
    for module in ["controller", "hysteresis", "stability"] {
        for banned in ["config", "plant"] {
            assert!(
                !graph[module].contains(banned),
                "{module} imports {banned}: it takes its parameters from its caller"
            );
        }
    }
    // The old cycle: the plant read its parameters out of the configuration.
    assert!(!graph["plant"].contains("config"));
    // The configuration is a composition root: only the simulator, which runs a whole
    // configuration, looks into it.
    let users: Vec<&String> = graph
        .iter()
        .filter(|(_, refs)| refs.contains("config"))
        .map(|(m, _)| m)
        .collect();
    assert_eq!(users, ["sim"], "modules that import config");
}

#[test]
fn the_node_crates_do_not_know_each_other() {
    for (crate_dir, other) in [("master-node", "slave"), ("slave-node", "master")] {
        let dir = root().join(crate_dir);
        let manifest = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap();
        assert!(
            !manifest.contains(&format!("{other}-node")),
            "{crate_dir} depends on {other}-node"
        );
        let mut files = vec![];
        rust_files(&dir.join("src"), &mut files);
        for f in files {
            assert!(
                !code(&f).contains(&format!("{other}_node")),
                "{} uses {other}_node",
                f.display()
            );
        }
    }
}

#[test]
fn the_reference_parser_sees_grouped_and_nested_imports() {
    let refs = crate_refs("use crate::{a::B, c, d::{e, f}};\nlet x = crate::g::h();");
    let want: BTreeSet<String> = ["a", "c", "d", "g"].iter().map(|s| s.to_string()).collect();
    assert_eq!(refs, want);
}

/// The module paths a use-tree names, from its text right after `crate::` or `super::`:
/// `a::b::C`, `{a::{self, X}, b}` … (identifiers only; the last segment may be an item).
fn use_paths(text: &str) -> Vec<Vec<String>> {
    fn tree(chars: &[char], i: &mut usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) {
        let mut path = prefix;
        loop {
            while *i < chars.len() && chars[*i].is_whitespace() {
                *i += 1;
            }
            if *i < chars.len() && chars[*i] == '{' {
                *i += 1;
                loop {
                    tree(chars, i, path.clone(), out);
                    while *i < chars.len() && chars[*i].is_whitespace() {
                        *i += 1;
                    }
                    match chars.get(*i) {
                        Some(',') => *i += 1,
                        Some('}') => {
                            *i += 1;
                            return;
                        }
                        _ => return,
                    }
                    while *i < chars.len() && chars[*i].is_whitespace() {
                        *i += 1;
                    }
                    if chars.get(*i) == Some(&'}') {
                        *i += 1;
                        return;
                    }
                }
            }
            let start = *i;
            while *i < chars.len() && (chars[*i].is_alphanumeric() || chars[*i] == '_') {
                *i += 1;
            }
            let ident: String = chars[start..*i].iter().collect();
            if !ident.is_empty() && ident != "self" {
                path.push(ident);
            }
            if chars.get(*i) == Some(&':') && chars.get(*i + 1) == Some(&':') {
                *i += 2;
                continue;
            }
            if !path.is_empty() {
                out.push(path);
            }
            return;
        }
    }
    let chars: Vec<char> = text.chars().collect();
    let mut out = vec![];
    tree(&chars, &mut 0, vec![], &mut out);
    out
}

/// The module path of a source file under its crate root (`recorder/csv.rs` → recorder::csv;
/// `mod.rs`, `lib.rs` and `main.rs` are their folder's module).
fn module_of(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap_or_default();
    let stem = last.trim_end_matches(".rs");
    if !["mod", "lib", "main"].contains(&stem) {
        parts.push(stem.to_string());
    }
    parts
}

/// The files of one crate (`src_dir`) and which others each names through `crate::` and
/// `super::` paths, a child naming its own ancestors left out (that is the module tree itself,
/// not an import between rooms).
fn file_graph(src_dir: &Path) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let mut files = vec![];
    rust_files(src_dir, &mut files);
    let modules: BTreeSet<Vec<String>> = files
        .iter()
        .filter(|f| !f.starts_with(src_dir.join("bin")))
        .map(|f| module_of(f.strip_prefix(src_dir).unwrap()))
        .collect();
    let mut graph = BTreeMap::new();
    for f in &files {
        if f.starts_with(src_dir.join("bin")) {
            continue;
        }
        let rel = f.strip_prefix(src_dir).unwrap();
        let me = module_of(rel);
        let text = code(f);
        let mut targets = BTreeSet::new();
        for prefix in ["crate::", "super::"] {
            for (i, _) in text.match_indices(prefix) {
                // A `super::` right after another is read by the loop below.
                if i >= 2 && &text[i - 2..i] == "::" {
                    continue;
                }
                let mut base: Vec<String> = if prefix == "crate::" {
                    vec![]
                } else {
                    // A folder module's `super` is its parent; a file's is its folder's module.
                    let mut b = me.clone();
                    b.pop();
                    b
                };
                let mut rest = &text[i + prefix.len()..];
                while let Some(r) = rest.strip_prefix("super::") {
                    base.pop();
                    rest = r;
                }
                for path in use_paths(rest) {
                    let mut full = base.clone();
                    full.extend(path);
                    // The longest prefix that is a file of the crate.
                    while !full.is_empty() && !modules.contains(&full) {
                        full.pop();
                    }
                    let ancestor = me.starts_with(&full);
                    if !full.is_empty() && full != me && !ancestor {
                        targets.insert(full);
                    }
                }
            }
        }
        graph.insert(me, targets);
    }
    graph
}

/// A circle of files in `graph`, if there is one.
fn circle(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> Option<Vec<String>> {
    fn visit(
        n: &Vec<String>,
        graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        state: &mut BTreeMap<Vec<String>, u8>,
        stack: &mut Vec<Vec<String>>,
    ) -> Option<Vec<String>> {
        state.insert(n.clone(), 1);
        stack.push(n.clone());
        for m in graph.get(n).into_iter().flatten() {
            match state.get(m) {
                Some(1) => {
                    let from = stack.iter().position(|x| x == m).unwrap();
                    let mut c: Vec<String> = stack[from..].iter().map(|p| p.join("::")).collect();
                    c.push(m.join("::"));
                    return Some(c);
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(m, graph, state, stack) {
                        return Some(c);
                    }
                }
            }
        }
        stack.pop();
        state.insert(n.clone(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in graph.keys() {
        if !state.contains_key(n) {
            if let Some(c) = visit(n, graph, &mut state, &mut vec![]) {
                return Some(c);
            }
        }
    }
    None
}

#[test]
fn no_files_of_a_crate_import_each_other_in_a_circle() {
    for crate_src in [
        "common/src",
        "link/src",
        "netem/src",
        "master-node/src",
        "slave-node/src",
        "src",
    ] {
        let graph = file_graph(&root().join(crate_src));
        assert!(
            graph.len() > 1 || crate_src.ends_with("-node/src"),
            "{crate_src}: {graph:?}"
        );
        if let Some(c) = circle(&graph) {
            panic!("{crate_src}: a circle of imports: {}", c.join(" → "));
        }
    }
}

#[test]
fn the_file_graph_sees_siblings_through_super_and_crate_paths() {
    let paths = use_paths("{design::{self, Design}, model::ModifiedPi, span};");
    assert_eq!(
        paths,
        [
            vec!["design".to_string()],
            vec!["design".into(), "Design".into()],
            vec!["model".into(), "ModifiedPi".into()],
            vec!["span".into()],
        ]
    );
    let mut g = BTreeMap::new();
    let a = vec!["a".to_string()];
    let b = vec!["b".to_string()];
    g.insert(a.clone(), BTreeSet::from([b.clone()]));
    g.insert(b.clone(), BTreeSet::from([a.clone()]));
    assert_eq!(circle(&g), Some(vec!["a".into(), "b".into(), "a".into()]));
    g.get_mut(&b).unwrap().clear();
    assert_eq!(circle(&g), None);
}
