//! The tree's rules, checked: the library depends on no CLI or recording crate and holds no
//! anyhow; no import circle between source files; no source file over 600 lines outside the
//! kernels; the binary has no library target; only `app/record/` names rerun.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// The module path of a file under a crate's source root (`a/b.rs`, `a/b/mod.rs` -> [a, b]).
fn module_of(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel.with_extension("").iter().map(|s| s.to_string_lossy().to_string()).collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib" | "main")) {
        parts.pop();
    }
    parts
}

/// Source without line comments and without the `#[cfg(test)] mod tests` block at its end.
fn code_of(text: &str) -> String {
    let text = match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => text,
    };
    text.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

/// Paths `crate::a::b…` and `super::a…` named in `code`, each expanded over a `::{x, y}` group.
fn named_paths(code: &str, me: &[String], is_mod_file: bool) -> Vec<Vec<String>> {
    let bytes: Vec<char> = code.chars().collect();
    let mut out = Vec::new();
    let s: String = bytes.iter().collect();
    for start_kw in ["crate::", "super::"] {
        let mut from = 0;
        while let Some(i) = s[from..].find(start_kw) {
            let at = from + i;
            from = at + start_kw.len();
            if at > 0 && (s.as_bytes()[at - 1].is_ascii_alphanumeric() || s.as_bytes()[at - 1] == b'_') {
                continue;
            }
            let rest = &s[from..];
            let end = rest.find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':')).unwrap_or(rest.len());
            let segs: Vec<String> = rest[..end].split("::").filter(|x| !x.is_empty()).map(str::to_string).collect();
            let base: Vec<String> = if start_kw == "crate::" {
                Vec::new()
            } else {
                // `super` of a mod.rs is its folder's parent; of a.rs, the folder it sits in.
                let n = me.len();
                me[..n.saturating_sub(1)].to_vec()
            };
            let _ = is_mod_file;
            let full: Vec<String> = base.into_iter().chain(segs).collect();
            out.push(full.clone());
            if rest[end..].starts_with('{') {
                if let Some(close) = rest[end..].find('}') {
                    for item in rest[end + 1..end + close].split(',') {
                        let item = item.trim().split(" as ").next().unwrap_or("").trim();
                        if !item.is_empty() && item != "self" {
                            out.push(full.iter().cloned().chain(item.split("::").map(str::to_string)).collect());
                        }
                    }
                }
            }
        }
    }
    out
}

/// File-level import graph of one crate: file -> files it names.
fn import_graph(src: &Path) -> BTreeMap<PathBuf, BTreeSet<PathBuf>> {
    let files = rust_files(src);
    let modules: BTreeMap<Vec<String>, PathBuf> = files.iter().map(|f| (module_of(f.strip_prefix(src).unwrap()), f.clone())).collect();
    let mut graph = BTreeMap::new();
    for f in &files {
        let rel = f.strip_prefix(src).unwrap();
        let me = module_of(rel);
        let is_mod = matches!(rel.file_name().and_then(|n| n.to_str()), Some("mod.rs" | "lib.rs" | "main.rs"));
        let code = code_of(&std::fs::read_to_string(f).unwrap());
        let mut to = BTreeSet::new();
        for path in named_paths(&code, &me, is_mod) {
            // The longest prefix of the path that is a module file.
            if let Some(target) = (1..=path.len()).rev().find_map(|n| modules.get(&path[..n])) {
                if target != f {
                    to.insert(target.clone());
                }
            }
        }
        graph.insert(f.clone(), to);
    }
    graph
}

/// Circles in a graph (strongly connected components with more than one file).
fn circles(graph: &BTreeMap<PathBuf, BTreeSet<PathBuf>>) -> Vec<Vec<PathBuf>> {
    // Kosaraju: finish order on the graph, then components on its reverse.
    fn visit(n: &PathBuf, g: &BTreeMap<PathBuf, BTreeSet<PathBuf>>, seen: &mut BTreeSet<PathBuf>, order: &mut Vec<PathBuf>) {
        if !seen.insert(n.clone()) {
            return;
        }
        for m in g.get(n).into_iter().flatten() {
            visit(m, g, seen, order);
        }
        order.push(n.clone());
    }
    let mut seen = BTreeSet::new();
    let mut order = Vec::new();
    for n in graph.keys() {
        visit(n, graph, &mut seen, &mut order);
    }
    let mut reverse: BTreeMap<PathBuf, BTreeSet<PathBuf>> = graph.keys().map(|k| (k.clone(), BTreeSet::new())).collect();
    for (a, bs) in graph {
        for b in bs {
            reverse.entry(b.clone()).or_default().insert(a.clone());
        }
    }
    let mut assigned = BTreeSet::new();
    let mut out = Vec::new();
    for n in order.iter().rev() {
        let mut comp = Vec::new();
        visit(n, &reverse, &mut assigned, &mut comp);
        if comp.len() > 1 {
            comp.sort();
            out.push(comp);
        }
    }
    out
}

#[test]
fn no_import_circle_between_source_files() {
    for src in ["model/src", "app"] {
        let graph = import_graph(&root().join(src));
        assert!(graph.len() > 5, "{src}: read {} files", graph.len());
        let found = circles(&graph);
        assert!(found.is_empty(), "{src}: import circles {found:#?}");
    }
}

/// The graph between the library's top-level modules (folders and files directly in src/).
fn layer_graph(src: &Path) -> BTreeMap<PathBuf, BTreeSet<PathBuf>> {
    let top = |f: &Path| -> PathBuf {
        f.strip_prefix(src).unwrap().components().next().map(|c| PathBuf::from(c.as_os_str()).with_extension("")).unwrap()
    };
    let mut layers: BTreeMap<PathBuf, BTreeSet<PathBuf>> = BTreeMap::new();
    for (from, tos) in import_graph(src) {
        let a = top(&from);
        let entry = layers.entry(a.clone()).or_default();
        entry.extend(tos.iter().map(|t| top(t)).filter(|b| *b != a));
    }
    layers
}

#[test]
fn the_library_layers_name_only_layers_below() {
    let layers = layer_graph(&root().join("model/src"));
    assert!(layers.len() > 8, "read {} layers", layers.len());
    let found = circles(&layers);
    assert!(found.is_empty(), "model/src: layers that name each other {found:#?}");
    // The kernels are the floor: candle, half and rayon only.
    assert!(layers[Path::new("kernels")].is_empty(), "kernels/ names {:?}", layers[Path::new("kernels")]);
}

#[test]
fn the_circle_check_finds_a_circle() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("lib.rs"), "pub mod a;\npub mod b;\npub mod c;\n").unwrap();
    std::fs::write(dir.path().join("a.rs"), "use crate::b::B;\n").unwrap();
    std::fs::write(dir.path().join("b.rs"), "use super::{c::C, x};\n").unwrap();
    std::fs::write(dir.path().join("c.rs"), "pub fn f() { crate::a::g() }\n").unwrap();
    let found = circles(&import_graph(dir.path()));
    assert_eq!(found.len(), 1, "{found:?}");
    assert_eq!(found[0].len(), 3);
}

#[test]
fn the_library_depends_on_no_cli_recording_or_anyhow_crate() {
    let manifest = std::fs::read_to_string(root().join("model/Cargo.toml")).unwrap();
    let deps = manifest.split("[dependencies]").nth(1).unwrap().split("\n[").next().unwrap();
    for name in ["clap", "rerun", "indicatif", "ctrlc", "anyhow", "tracing-subscriber"] {
        assert!(
            !deps.lines().any(|l| l.trim_start().starts_with(&format!("{name} ")) || l.trim_start().starts_with(&format!("{name}."))),
            "model/Cargo.toml depends on {name}"
        );
    }
    for f in rust_files(&root().join("model/src")) {
        let code = code_of(&std::fs::read_to_string(&f).unwrap());
        assert!(!code.contains("anyhow"), "{}: anyhow belongs to the binary", f.display());
    }
}

#[test]
fn source_files_stay_small_outside_the_kernels() {
    let mut long = Vec::new();
    for dir in ["model/src", "app", "tests"] {
        for f in rust_files(&root().join(dir)) {
            if f.components().any(|c| c.as_os_str() == "kernels") {
                continue;
            }
            let n = std::fs::read_to_string(&f).unwrap().lines().count();
            if n > 600 {
                long.push(format!("{} ({n} lines)", f.display()));
            }
        }
    }
    assert!(long.is_empty(), "over 600 lines: {long:?}");
}

#[test]
fn the_binary_has_no_library_target_and_only_record_names_rerun() {
    assert!(!root().join("app/lib.rs").exists(), "app/ is the binary: library code goes to model/");
    let manifest = std::fs::read_to_string(root().join("Cargo.toml")).unwrap();
    assert!(!manifest.contains("[lib]"), "the root package has a library target");
    for f in rust_files(&root().join("app")) {
        let rel = f.strip_prefix(root().join("app")).unwrap();
        if rel.starts_with("record") {
            continue;
        }
        let code = code_of(&std::fs::read_to_string(&f).unwrap());
        assert!(!code.contains("rerun::"), "{}: only app/record/ names rerun", f.display());
    }
}
