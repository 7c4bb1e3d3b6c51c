//! The layering of docs/architecture.md, checked on the sources: no two
//! modules of a crate import each other (directly or round a loop), and no
//! server module imports from a layer above its own.
//!
//! A module is a source file; an import is a `use` of, or a path through,
//! `crate::…`, `super::…` or a child module. A module and its own ancestors
//! are not compared (a parent declares and re-exports its children). Unit
//! test modules (`#[cfg(test)] mod tests { … }` at the end of a file, or a
//! `tests.rs`) are left out: tests may reach anywhere.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

type Module = Vec<String>;

/// The crates' source folders, from the workspace root.
const CRATES: [&str; 6] = [
    "server/src",
    "client/src",
    "dat/src",
    "sim/src",
    "proto/src",
    "src",
];

/// The server's top-level modules, bottom layer first (docs/architecture.md).
const SERVER_LAYERS: [&[&str]; 6] = [
    &[
        "domain",
        "error",
        "validate",
        "config",
        "tls",
        "transfer_slots",
        "metrics",
        "deadline",
        "connection_cap",
        "crash_points",
    ],
    &["store"],
    &["auth", "sessions", "peers", "health"],
    &["state"],
    &["artifacts", "round"],
    &["api"],
];

/// The round wing's modules, bottom layer first.
const ROUND_LAYERS: [&[&str]; 5] = [
    &["stage", "quality"],
    &["experience", "aggregate", "strategy"],
    &["lifecycle", "leases"],
    &["steps"],
    &["coordinator"],
];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .expect("source folder")
        .map(|e| e.expect("entry").path())
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

fn module_of(src: &Path, file: &Path) -> Module {
    let rel = file
        .strip_prefix(src)
        .expect("under src")
        .with_extension("");
    let mut parts: Module = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if matches!(
        parts.last().map(String::as_str),
        Some("lib" | "main" | "mod")
    ) {
        parts.pop();
    }
    parts
}

/// The file without line comments and without its unit-test module.
fn code_of(text: &str) -> String {
    let mut code: String = text
        .lines()
        .map(|line| match line.find("//") {
            Some(i) if !line[..i].contains('"') => &line[..i],
            _ => line,
        })
        .collect::<Vec<_>>()
        .join("\n");
    let mut from = 0;
    while let Some(i) = code[from..].find("#[cfg(test)]") {
        let at = from + i;
        let rest = code[at + "#[cfg(test)]".len()..].trim_start();
        if rest.starts_with("mod tests {") {
            code.truncate(at);
            break;
        }
        from = at + 1;
    }
    code
}

/// `a::{b, c::{d, e}}` spread into paths.
fn expand(tree: &str, prefix: &[String], out: &mut Vec<Vec<String>>) {
    let segments = |s: &str| -> Vec<String> {
        s.split("::")
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(str::to_owned)
            .collect()
    };
    let mut depth = 0;
    let mut part = String::new();
    let mut parts = Vec::new();
    for ch in tree.chars() {
        match ch {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(std::mem::take(&mut part));
                continue;
            }
            _ => {}
        }
        part.push(ch);
    }
    parts.push(part);
    for part in parts.iter().map(|p| p.trim()).filter(|p| !p.is_empty()) {
        let mut path = prefix.to_vec();
        if let (Some(open), Some(close)) = (part.find('{'), part.rfind('}')) {
            path.extend(segments(part[..open].trim_end().trim_end_matches("::")));
            expand(&part[open + 1..close], &path, out);
        } else {
            let name = part.split_whitespace().next().unwrap_or(part);
            path.extend(segments(name));
            out.push(path);
        }
    }
}

/// Every path the code names that may lead to a module of its crate.
fn paths_in(code: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    for statement in code.split(';') {
        let s = statement.trim_start();
        let s = s.strip_prefix("pub ").unwrap_or(s);
        let s = s
            .strip_prefix("pub(crate) ")
            .or_else(|| s.strip_prefix("pub(super) "))
            .unwrap_or(s);
        if let Some(tree) = s.strip_prefix("use ") {
            expand(tree, &[], &mut out);
        }
    }
    let bytes = code.as_bytes();
    for start in ["crate::", "super::", "self::"] {
        let mut from = 0;
        while let Some(i) = code[from..].find(start) {
            let at = from + i;
            from = at + start.len();
            if at > 0 && (bytes[at - 1].is_ascii_alphanumeric() || bytes[at - 1] == b'_') {
                continue;
            }
            let end = code[at..]
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':'))
                .map_or(code.len(), |e| at + e);
            out.push(
                code[at..end]
                    .split("::")
                    .filter(|s| !s.is_empty())
                    .map(str::to_owned)
                    .collect(),
            );
        }
    }
    out
}

/// Module → the modules it imports, for one crate.
fn imports(src: &Path) -> BTreeMap<Module, BTreeSet<Module>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    // A binary beside a library is a crate of its own.
    let has_lib = src.join("lib.rs").exists();
    let modules: BTreeMap<Module, PathBuf> = files
        .iter()
        .filter(|f| f.file_name().is_some_and(|n| n != "tests.rs"))
        .filter(|f| !(has_lib && *f == &src.join("main.rs")))
        .map(|f| (module_of(src, f), f.clone()))
        .collect();
    let resolve = |path: &[String]| -> Option<Module> {
        (0..=path.len())
            .rev()
            .map(|n| path[..n].to_vec())
            .find(|m| modules.contains_key(m))
    };
    let mut graph = BTreeMap::new();
    for (module, file) in &modules {
        let code = code_of(&std::fs::read_to_string(file).expect("source"));
        let mut targets = BTreeSet::new();
        for path in paths_in(&code) {
            let Some(first) = path.first() else { continue };
            let absolute: Vec<String> = match first.as_str() {
                "crate" => path[1..].to_vec(),
                "super" | "self" => {
                    let mut base = module.clone();
                    let mut rest = &path[..];
                    while let Some(head) = rest.first() {
                        match head.as_str() {
                            "super" => {
                                base.pop();
                            }
                            "self" => {}
                            _ => break,
                        }
                        rest = &rest[1..];
                    }
                    base.extend(rest.iter().cloned());
                    base
                }
                child => {
                    let mut candidate = module.clone();
                    candidate.push(child.to_owned());
                    if !modules.contains_key(&candidate) {
                        continue;
                    }
                    let mut base = module.clone();
                    base.extend(path.iter().cloned());
                    base
                }
            };
            if let Some(target) = resolve(&absolute) {
                let related = target.starts_with(module) || module.starts_with(&target);
                if !related {
                    targets.insert(target);
                }
            }
        }
        graph.insert(module.clone(), targets);
    }
    graph
}

fn name(module: &Module) -> String {
    if module.is_empty() {
        "<root>".into()
    } else {
        module.join("::")
    }
}

/// The import cycles of a graph, each as the loop's modules.
fn cycles(graph: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<Vec<String>> {
    fn visit(
        node: &Module,
        graph: &BTreeMap<Module, BTreeSet<Module>>,
        stack: &mut Vec<Module>,
        done: &mut BTreeSet<Module>,
        found: &mut Vec<Vec<String>>,
    ) {
        if let Some(at) = stack.iter().position(|m| m == node) {
            found.push(stack[at..].iter().map(name).collect());
            return;
        }
        if done.contains(node) {
            return;
        }
        stack.push(node.clone());
        for next in graph.get(node).into_iter().flatten() {
            visit(next, graph, stack, done, found);
        }
        stack.pop();
        done.insert(node.clone());
    }
    let mut found = Vec::new();
    let mut done = BTreeSet::new();
    for node in graph.keys() {
        visit(node, graph, &mut Vec::new(), &mut done, &mut found);
    }
    found
}

#[test]
fn no_two_modules_import_each_other() {
    let mut all = Vec::new();
    for krate in CRATES {
        for cycle in cycles(&imports(&root().join(krate))) {
            all.push(format!("{krate}: {}", cycle.join(" → ")));
        }
    }
    assert!(all.is_empty(), "import cycles:\n{}", all.join("\n"));
}

/// The edges whose target sits in a higher layer than their source, where a
/// module's layer is that of its first path segment after `prefix`.
fn upward(
    graph: &BTreeMap<Module, BTreeSet<Module>>,
    prefix: &[&str],
    layers: &[&[&str]],
) -> Vec<String> {
    let layer_of = |m: &Module| -> Option<usize> {
        let rest = m.strip_prefix(&prefix.iter().map(|s| s.to_string()).collect::<Vec<_>>()[..])?;
        let top = rest.first()?;
        layers.iter().position(|l| l.contains(&top.as_str()))
    };
    let mut bad = Vec::new();
    for (from, targets) in graph {
        for to in targets {
            if let (Some(a), Some(b)) = (layer_of(from), layer_of(to))
                && b > a
            {
                bad.push(format!("{} → {}", name(from), name(to)));
            }
        }
    }
    bad
}

#[test]
fn no_server_module_imports_from_the_layer_above() {
    let graph = imports(&root().join("server/src"));
    let known: BTreeSet<&str> = SERVER_LAYERS
        .iter()
        .flat_map(|l| l.iter().copied())
        .collect();
    let unplaced: Vec<String> = graph
        .keys()
        .filter_map(|m| m.first())
        .filter(|top| !known.contains(top.as_str()))
        .map(String::clone)
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    assert!(
        unplaced.is_empty(),
        "modules without a layer in docs/architecture.md: {unplaced:?}"
    );
    let mut bad = upward(&graph, &[], &SERVER_LAYERS);
    bad.extend(upward(&graph, &["round"], &ROUND_LAYERS));
    assert!(
        bad.is_empty(),
        "imports from a layer above:\n{}",
        bad.join("\n")
    );
}

#[test]
fn the_checker_sees_a_cycle_and_an_upward_import() {
    let m = |s: &str| s.split("::").map(str::to_owned).collect::<Module>();
    let mut graph = BTreeMap::new();
    graph.insert(m("store"), BTreeSet::from([m("round")]));
    graph.insert(m("round"), BTreeSet::from([m("store")]));
    assert_eq!(cycles(&graph).len(), 1);
    assert_eq!(upward(&graph, &[], &SERVER_LAYERS), vec!["store → round"]);
    let mut paths = Vec::new();
    expand("a::{b, c::{d, e as f}}", &[], &mut paths);
    assert_eq!(paths, vec![m("a::b"), m("a::c::d"), m("a::c::e")]);
}
