//! The shape of the tree: no source file over 700 lines (main.rs at most 300); the library's
//! stages (its top-level modules) in `STAGES`' order, each importing only stages before it;
//! no import cycle between the files of one directory; no path of imports from the
//! real-observation path (`SIMULATOR_FREE`) to the simulator, tests included; and PyTorch's
//! parameter names spelled in model/net.rs alone.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The library's stages in order: each imports only stages before it (README, "Layout"). The
/// simulator comes after perception and planning: a producer of frames, which they never
/// import (the test tails aside, which `the_real_observation_path_imports_nothing_of_the_simulator`
/// holds to the same rule).
const STAGES: [&str; 20] = [
    "error",
    "gpu",
    "shaders",
    "backend",
    "io",
    "raster",
    "ops",
    "rng",
    "scene",
    "bridge",
    "tokens",
    "model",
    "train",
    "perception",
    "plan",
    "sim",
    "episodes",
    "eval",
    "view",
    "bench",
];

/// The stages a user's recordings go through: none of them reaches `sim` by any path of
/// imports, tests included.
const SIMULATOR_FREE: [&str; 6] = ["scene", "bridge", "tokens", "model", "perception", "plan"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn no_source_file_is_over_700_lines_and_main_over_300() {
    let mut files = Vec::new();
    for dir in ["src", "kernels_tests"] {
        rust_files(&root().join(dir), &mut files);
    }
    for f in files {
        let lines = std::fs::read_to_string(&f).unwrap().lines().count();
        let limit = if f.ends_with("src/main.rs") { 300 } else { 700 };
        assert!(
            lines <= limit,
            "{} has {lines} lines (limit {limit})",
            f.display()
        );
    }
}

/// A library file's module path (`sim::room`; `sim` for sim/mod.rs), or `None` for the crate
/// root and the command line.
fn module_of(src: &Path, file: &Path) -> Option<Vec<String>> {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into()).collect();
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    let bin = parts == ["main"] || parts.first().is_some_and(|p| p == "cli");
    (!bin && parts != ["lib"] && !parts.is_empty()).then_some(parts)
}

/// Every path named after `prefix` (`crate::`, `super::`, `pub use `) in `text`, with
/// `{a, b::{c, d}}` lists expanded.
fn paths_after(text: &str, prefix: &str) -> Vec<Vec<String>> {
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    let mut out = Vec::new();
    for (at, _) in text.match_indices(prefix) {
        if !text[..at].ends_with(ident) {
            use_tree(&text[at + prefix.len()..], &[], &mut out);
        }
    }
    out
}

/// Reads one use tree at the start of `s` below `base` into `out`; returns the bytes read.
fn use_tree(s: &str, base: &[String], out: &mut Vec<Vec<String>>) -> usize {
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    let skip = |i: usize| i + s[i..].len() - s[i..].trim_start().len();
    let mut path = base.to_vec();
    let mut i = skip(0);
    loop {
        if s[i..].starts_with('{') {
            i += 1;
            loop {
                i = skip(i);
                if s[i..].starts_with('}') {
                    return i + 1;
                }
                let read = use_tree(&s[i..], &path, out);
                if read == 0 {
                    return i;
                }
                i = skip(i + read);
                if s[i..].starts_with(',') {
                    i += 1;
                }
            }
        }
        let end = s[i..].find(|c: char| !ident(c)).unwrap_or(s.len() - i);
        if end == 0 {
            break;
        }
        path.push(s[i..i + end].to_string());
        i += end;
        match s[i..].strip_prefix("::") {
            Some(_) => i += 2,
            None => break,
        }
    }
    if path.len() > base.len() {
        out.push(path);
    }
    i
}

/// Each library module's dependencies on other modules (by `crate::` and `super::` paths,
/// comments left out; `#[cfg(test)]` tails too unless `with_tests`).
fn module_graph(with_tests: bool) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let src = root().join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let texts: BTreeMap<Vec<String>, String> = files
        .iter()
        .filter_map(|f| Some((module_of(&src, f)?, std::fs::read_to_string(f).unwrap())))
        .collect();
    let resolve = |path: &[String]| -> Option<Vec<String>> {
        (1..=path.len())
            .rev()
            .map(|k| path[..k].to_vec())
            .find(|m| texts.contains_key(m))
    };
    // `pub use backend::{BackendKind, Device};` in lib.rs: Device -> backend.
    let lib = std::fs::read_to_string(src.join("lib.rs")).unwrap();
    let root_exports: BTreeMap<String, Vec<String>> = paths_after(&lib, "pub use ")
        .into_iter()
        .filter(|p| p.len() > 1)
        .map(|p| (p[p.len() - 1].clone(), p[..p.len() - 1].to_vec()))
        .collect();
    let mut graph = BTreeMap::new();
    for (module, text) in &texts {
        let (code, tests) = split_tests(text);
        let mut deps = BTreeSet::new();
        let mut add = |path: Vec<String>| {
            if let Some(m) = resolve(&path).filter(|m| m != module) {
                deps.insert(m);
            }
        };
        // The tests module sits one level below its file.
        let parts = [(code, 0)]
            .into_iter()
            .chain(with_tests.then_some((tests, 1)));
        for (code, depth) in parts {
            for path in paths_after(&code, "crate::") {
                // A name the crate root re-exports stands for its module.
                match root_exports.get(&path[0]) {
                    Some(module) => add([module.clone(), path[1..].to_vec()].concat()),
                    None => add(path),
                }
            }
            for (up, path) in super_paths(&code) {
                // `super::` from a file is its parent; from its tests, the file.
                let up = (up - depth).min(module.len());
                add([module[..module.len() - up].to_vec(), path].concat());
            }
        }
        graph.insert(module.clone(), deps);
    }
    graph
}

/// A file's code before its `#[cfg(test)] mod tests` and the tests, comments removed.
fn split_tests(text: &str) -> (String, String) {
    let strip = |t: &str| -> String {
        t.lines()
            .map(|l| l.split("//").next().unwrap())
            .collect::<Vec<_>>()
            .join("\n")
    };
    match text.split_once("#[cfg(test)]\nmod tests") {
        Some((code, tests)) => (strip(code), strip(tests)),
        None => (strip(text), String::new()),
    }
}

/// Every path after a chain of `super::` in `text`: how many levels up, and the path.
fn super_paths(text: &str) -> Vec<(usize, Vec<String>)> {
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_' || c == ':';
    let mut out = Vec::new();
    for (at, _) in text.match_indices("super::") {
        if text[..at].ends_with(ident) {
            continue; // inside a chain (`super::super::`) or a longer name
        }
        let mut rest = &text[at..];
        let mut up = 0;
        while let Some(r) = rest.strip_prefix("super::") {
            up += 1;
            rest = r;
        }
        let mut paths = Vec::new();
        use_tree(rest, &[], &mut paths);
        out.extend(paths.into_iter().map(|p| (up, p)));
    }
    out
}

/// The strongly connected sets of more than one node.
fn cycles(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> Vec<Vec<Vec<String>>> {
    let reach = |from: &Vec<String>| {
        let (mut seen, mut stack) = (BTreeSet::new(), vec![from.clone()]);
        while let Some(n) = stack.pop() {
            for m in graph.get(&n).into_iter().flatten() {
                if seen.insert(m.clone()) {
                    stack.push(m.clone());
                }
            }
        }
        seen
    };
    let reached: BTreeMap<_, _> = graph.keys().map(|n| (n.clone(), reach(n))).collect();
    let mut out: Vec<Vec<Vec<String>>> = Vec::new();
    for n in graph.keys() {
        let set: Vec<Vec<String>> = graph
            .keys()
            .filter(|m| *m != n && reached[n].contains(*m) && reached[*m].contains(n))
            .chain(std::iter::once(n))
            .cloned()
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        if set.len() > 1 && !out.contains(&set) {
            out.push(set);
        }
    }
    out
}

#[test]
fn stages_import_only_earlier_stages_and_files_of_a_directory_form_no_cycle() {
    let graph = module_graph(false);
    assert!(graph.contains_key(&vec!["sim".to_string(), "room".to_string()]));
    // Stages: the top-level modules.
    let mut stages: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (m, deps) in &graph {
        let entry = stages.entry(m[0].clone()).or_default();
        entry.extend(deps.iter().map(|d| d[0].clone()).filter(|d| *d != m[0]));
    }
    assert!(stages["sim"].contains("rng"));
    let listed: BTreeSet<String> = STAGES.iter().map(|s| s.to_string()).collect();
    let found: BTreeSet<String> = stages.keys().cloned().collect();
    assert_eq!(found, listed, "the stages in src/ and those STAGES lists");
    let rank = |s: &str| STAGES.iter().position(|t| *t == s).unwrap();
    for (stage, deps) in &stages {
        for d in deps {
            assert!(
                rank(d) < rank(stage),
                "{stage} imports {d}, which comes after it in the stage order"
            );
        }
    }
    // The README writes the same order.
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    let flat: String = readme.split_whitespace().collect::<Vec<_>>().join(" ");
    assert!(
        flat.contains(&STAGES.join(", ")),
        "README's layout section writes another stage order than {STAGES:?}"
    );
    // Files of one directory.
    let dirs: BTreeSet<Vec<String>> = graph.keys().map(|m| m[..m.len() - 1].to_vec()).collect();
    for dir in dirs.iter().filter(|d| !d.is_empty()) {
        let inside = |m: &Vec<String>| m.len() == dir.len() + 1 && m[..dir.len()] == dir[..];
        let local: BTreeMap<_, BTreeSet<_>> = graph
            .iter()
            .filter(|(m, _)| inside(m))
            .map(|(m, deps)| {
                (
                    m.clone(),
                    deps.iter().filter(|d| inside(d)).cloned().collect(),
                )
            })
            .collect();
        assert_eq!(cycles(&local), Vec::<Vec<Vec<String>>>::new(), "in {dir:?}");
    }
}

/// The path of imports from `from` to the first module `to` accepts, if any (breadth first).
fn path_to(
    graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
    from: &[String],
    to: impl Fn(&[String]) -> bool,
) -> Option<Vec<String>> {
    let mut came_from: BTreeMap<Vec<String>, Vec<String>> = BTreeMap::new();
    let mut queue = std::collections::VecDeque::from([from.to_vec()]);
    while let Some(n) = queue.pop_front() {
        if to(&n) {
            let mut path = vec![n.join("::")];
            let mut at = n;
            while let Some(prev) = came_from.get(&at) {
                path.push(prev.join("::"));
                at = prev.clone();
            }
            path.reverse();
            return Some(path);
        }
        for m in graph.get(&n).into_iter().flatten() {
            if m[..] != *from && !came_from.contains_key(m) {
                came_from.insert(m.clone(), n.clone());
                queue.push_back(m.clone());
            }
        }
    }
    None
}

/// A user's recordings go through `SIMULATOR_FREE` alone: no module there, its tests
/// included, imports `sim` directly, through a re-export or through another module.
#[test]
fn the_real_observation_path_imports_nothing_of_the_simulator() {
    let graph = module_graph(true);
    let mut checked = 0;
    for m in graph
        .keys()
        .filter(|m| SIMULATOR_FREE.contains(&m[0].as_str()))
    {
        checked += 1;
        let path = path_to(&graph, m, |n| n[0] == "sim");
        assert_eq!(path, None, "a path of imports to the simulator");
    }
    assert!(checked > 20, "{checked} modules checked");
    // The rule bites: eval reaches the simulator.
    let eval = vec!["eval".to_string(), "run".to_string()];
    assert!(path_to(&graph, &eval, |n| n[0] == "sim").is_some());
}

#[test]
fn pytorch_parameter_names_are_spelled_in_model_net_alone() {
    let mut files = Vec::new();
    for dir in ["src", "kernels_tests"] {
        rust_files(&root().join(dir), &mut files);
    }
    let names = [
        "\"encoder.0",
        "\"encoder.2",
        "\"decoder.0",
        "\"decoder.2",
        "\"pointer.query",
        "\"pointer.key",
        "\"pointer.stay",
        "\"layers.",
        "self_attn.",
        "type_embedding.weight",
        "\"final_norm",
        "}.norm1",
        "}.linear1",
    ];
    for f in files
        .iter()
        .filter(|f| !f.ends_with("model/net.rs") && !f.ends_with("structure.rs"))
    {
        let text = std::fs::read_to_string(f).unwrap();
        for name in names {
            assert!(!text.contains(name), "{} spells `{name}`", f.display());
        }
    }
}

/// No file of `SIMULATOR_FREE` names a `sim::` path anywhere in its code, tests included, and
/// the crate root neither re-exports nor aliases `sim`: the import graph's rule above cannot be
/// slipped by a path form it does not parse (`use crate as c; c::sim::...`).
#[test]
fn the_real_observation_path_names_no_simulator_path() {
    let src = root().join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    let mut checked = 0;
    for f in &files {
        let Some(m) = module_of(&src, f) else {
            continue;
        };
        if !SIMULATOR_FREE.contains(&m[0].as_str()) {
            continue;
        }
        checked += 1;
        let (code, tests) = split_tests(&std::fs::read_to_string(f).unwrap());
        for part in [code, tests] {
            let named = part
                .match_indices("sim::")
                .any(|(at, _)| !part[..at].ends_with(ident));
            assert!(!named, "{} names a `sim::` path", f.display());
        }
    }
    assert!(checked > 20, "{checked} files checked");
    let (lib, _) = split_tests(&std::fs::read_to_string(src.join("lib.rs")).unwrap());
    let mentions: Vec<&str> = lib
        .lines()
        .filter(|l| {
            l.match_indices("sim")
                .any(|(at, _)| !l[..at].ends_with(ident) && !l[at + 3..].starts_with(ident))
        })
        .collect();
    assert_eq!(
        mentions,
        ["pub mod sim;"],
        "lib.rs names sim only to declare it"
    );
}

#[test]
fn super_chains_climb_and_tests_sit_one_level_down() {
    let text = "use super::a::B;\nuse super::super::sim::room::Room;\nlet x = super::{c, d::E};";
    let got = super_paths(text);
    let s = |p: &[&str]| p.iter().map(|s| s.to_string()).collect::<Vec<String>>();
    assert_eq!(
        got,
        [
            (1, s(&["a", "B"])),
            (2, s(&["sim", "room", "Room"])),
            (1, s(&["c"])),
            (1, s(&["d", "E"])),
        ]
    );
    let (code, tests) =
        split_tests("use x;\n#[cfg(test)]\nmod tests {\n    use super::*; // all\n}");
    assert_eq!(code, "use x;");
    assert!(tests.contains("use super::*;") && !tests.contains("all"));
}

#[test]
fn use_trees_expand_nested_lists() {
    let text = "use crate::{a::{b, c::D}, e};\nlet x = crate::f::G::new();\nuse super::{h, i::J};";
    let got = paths_after(text, "crate::");
    let want = [
        vec!["a", "b"],
        vec!["a", "c", "D"],
        vec!["e"],
        vec!["f", "G", "new"],
    ];
    let want: Vec<Vec<String>> = want
        .iter()
        .map(|p| p.iter().map(|s| s.to_string()).collect())
        .collect();
    assert_eq!(got, want);
    assert_eq!(paths_after(text, "super::").len(), 2);
}
