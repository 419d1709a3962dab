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
