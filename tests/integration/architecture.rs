//! The module graph points one way, down: no module imports a module that
//! imports it back, the application's layers (cli → teleop/train →
//! expert/record → sim → metrics) are only entered from above, and the
//! simulator and trainers reach the robot model without the transport crate.
//!
//! The check reads the sources as text: every `crate::…`, `super::…`,
//! `self::…` and `dexbridge::…` path outside comments and `#[cfg(test)]`
//! modules is an edge from its file to the module file it names (through
//! the re-exports of a `mod.rs`), except a parent's `mod`/`pub use` of its
//! own children.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Layers of the application library: a module may import only from
/// modules of a strictly lower rank (or from inside itself). A new
/// top-level module needs a row here.
const LIB_LAYERS: &[(&str, u8)] = &[
    ("metrics", 0),
    ("sim", 1),
    ("expert", 2),
    ("record", 2),
    ("teleop", 3),
    ("train", 3),
];

/// Workspace crates each top-level module may use. The simulator, the
/// expert and the trainers reach the robot without the transport crate
/// (zenoh, iceoryx2, mcap).
const CRATE_RULES: &[(&str, &[&str])] = &[
    ("metrics", &[]),
    ("sim", &["dexbridge_robot"]),
    ("expert", &["dexbridge_robot"]),
    ("record", &["dexbridge_robot", "dexbridge_datasets"]),
    ("train", &["dexbridge_robot", "dexbridge_datasets"]),
    (
        "teleop",
        &["dexbridge_robot", "dexbridge_bridge", "dexbridge_datasets"],
    ),
];

/// Workspace crates each crate of ours may depend on (Cargo.toml).
const CRATE_DEPS: &[(&str, &[&str])] = &[
    ("robot", &[]),
    ("datasets", &[]),
    ("bridge", &["dexbridge-robot"]),
];

const OUR_CRATES: &[&str] = &["dexbridge_robot", "dexbridge_bridge", "dexbridge_datasets"];

/// One source file of a crate.
struct ModFile {
    /// Module path (`train::nn::dense`; empty for the crate root).
    path: Vec<String>,
    /// File, for messages.
    file: PathBuf,
    /// Code with comments and test modules removed.
    code: String,
    /// A `mod.rs`, `lib.rs` or `main.rs`.
    is_dir_root: bool,
}

/// The modules of one crate, keyed by path.
struct Crate {
    mods: BTreeMap<Vec<String>, ModFile>,
    /// Re-exports of each module: name → module path it comes from.
    reexports: BTreeMap<Vec<String>, BTreeMap<String, Vec<String>>>,
}

fn module_path(src: &Path, file: &Path) -> (Vec<String>, bool) {
    let rel = file.strip_prefix(src).unwrap();
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs").to_string();
    let is_dir_root = matches!(stem.as_str(), "mod" | "lib" | "main");
    if !is_dir_root {
        parts.push(stem);
    }
    (parts, is_dir_root)
}

/// Removes comments, string literals and everything from the first
/// `#[cfg(test)]` on (test modules close their files).
fn strip(text: &str) -> String {
    let text = match text.find("#[cfg(test)]") {
        Some(i) => &text[..i],
        None => text,
    };
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'/' && b.get(i + 1) == Some(&b'/') {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if b[i] == b'/' && b.get(i + 1) == Some(&b'*') {
            i += 2;
            while i + 1 < b.len() && !(b[i] == b'*' && b[i + 1] == b'/') {
                i += 1;
            }
            i += 2;
        } else if b[i] == b'"' {
            // A raw string's `r#"` prefix was copied already; skip to the
            // closing quote (escapes honoured), keep the quotes.
            out.push('"');
            i += 1;
            while i < b.len() && b[i] != b'"' {
                if b[i] == b'\\' {
                    i += 1;
                }
                i += 1;
            }
            out.push('"');
            i += 1;
        } else if b[i] == b'\'' && i + 2 < b.len() && (b[i + 2] == b'\'' || b[i + 1] == b'\\') {
            // A char literal such as '"' or '\n'.
            let start = if b[i + 1] == b'\\' { i + 3 } else { i + 2 };
            i = text[start..].find('\'').map_or(b.len(), |e| start + e + 1);
            out.push_str("' '");
        } else {
            out.push(b[i] as char);
            i += 1;
        }
    }
    out
}

fn read_crate(src: &Path) -> Crate {
    let mut files = Vec::new();
    collect(src, &mut files);
    let mut mods = BTreeMap::new();
    for file in files {
        let (path, is_dir_root) = module_path(src, &file);
        let text = std::fs::read_to_string(&file).unwrap();
        mods.insert(
            path.clone(),
            ModFile {
                path,
                file,
                code: strip(&text),
                is_dir_root,
            },
        );
    }
    let mut reexports = BTreeMap::new();
    for m in mods.values() {
        let mut map = BTreeMap::new();
        for stmt in use_statements(&m.code) {
            if !stmt.public {
                continue;
            }
            for p in expand_use(&stmt.tree) {
                let Some(name) = p.last().cloned() else {
                    continue;
                };
                let head = &p[..p.len() - 1];
                if let Some(target) = resolve_module(&mods, &m.path, head) {
                    map.insert(name, target);
                }
            }
        }
        reexports.insert(m.path.clone(), map);
    }
    Crate { mods, reexports }
}

fn collect(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            collect(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// A `use` statement: whether it re-exports, and its tree text.
struct UseStmt {
    public: bool,
    tree: String,
}

fn use_statements(code: &str) -> Vec<UseStmt> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(i) = find_word(rest, "use") {
        let before = rest[..i].trim_end();
        let public = before.ends_with("pub") || before.ends_with(')') && before.contains("pub(");
        let after = &rest[i + 3..];
        let end = after.find(';').unwrap_or(after.len());
        out.push(UseStmt {
            public,
            tree: compact(&after[..end]),
        });
        rest = &after[end..];
    }
    out
}

/// A `use` tree with white space removed, except the single spaces around `as`.
fn compact(tree: &str) -> String {
    let spaced = tree.split_whitespace().collect::<Vec<_>>().join(" ");
    let mut out = String::with_capacity(spaced.len());
    let b = spaced.as_bytes();
    for (i, c) in spaced.char_indices() {
        let keep = c != ' ' || {
            let prev = b[i - 1];
            let next = b[i + 1];
            (prev.is_ascii_alphanumeric() || prev == b'_')
                && (next.is_ascii_alphanumeric() || next == b'_')
        };
        if keep {
            out.push(c);
        }
    }
    out
}

fn find_word(s: &str, w: &str) -> Option<usize> {
    let b = s.as_bytes();
    let mut from = 0;
    while let Some(j) = s[from..].find(w) {
        let i = from + j;
        let ok_before = i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_');
        let ok_after = b
            .get(i + w.len())
            .is_none_or(|c| !(c.is_ascii_alphanumeric() || *c == b'_'));
        if ok_before && ok_after {
            return Some(i);
        }
        from = i + w.len();
    }
    None
}

/// Flattens `a::{b, c::{d, e as f}}` into paths `[a, b]`, `[a, c, d]`, `[a, c, e]`.
fn expand_use(tree: &str) -> Vec<Vec<String>> {
    fn go(prefix: &[String], t: &str, out: &mut Vec<Vec<String>>) {
        let t = t.trim_start_matches("::");
        if let Some(open) = t.find('{') {
            let head: Vec<String> = t[..open]
                .split("::")
                .filter(|s| !s.is_empty())
                .map(String::from)
                .collect();
            let mut p = prefix.to_vec();
            p.extend(head);
            let inner = &t[open + 1..t.rfind('}').unwrap_or(t.len())];
            let mut depth = 0;
            let mut start = 0;
            for (k, c) in inner.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        go(&p, &inner[start..k], out);
                        start = k + 1;
                    }
                    _ => {}
                }
            }
            go(&p, &inner[start..], out);
        } else {
            let t = t.split(' ').next().unwrap_or(t);
            let mut p = prefix.to_vec();
            p.extend(
                t.split("::")
                    .filter(|s| !s.is_empty() && *s != "*")
                    .map(String::from),
            );
            if p.len() > prefix.len() || !prefix.is_empty() {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    go(&[], tree, &mut out);
    out
}

/// The module a path names, relative to module `from` (`crate::a::b::Item`,
/// `super::x`, `self::y`): the longest prefix that is a module of the crate.
fn resolve_module(
    mods: &BTreeMap<Vec<String>, ModFile>,
    from: &[String],
    path: &[String],
) -> Option<Vec<String>> {
    let mut base: Vec<String>;
    let mut rest = path;
    match rest.first().map(String::as_str) {
        Some("crate") => {
            base = Vec::new();
            rest = &rest[1..];
        }
        Some("self") => {
            base = from.to_vec();
            rest = &rest[1..];
        }
        Some("super") => {
            base = from.to_vec();
            while rest.first().map(String::as_str) == Some("super") {
                base.pop()?;
                rest = &rest[1..];
            }
        }
        _ => {
            // A path relative to the current module (`use child::X` in a mod.rs).
            let mut cand = from.to_vec();
            cand.push(rest.first()?.clone());
            if !mods.contains_key(&cand) {
                return None;
            }
            base = from.to_vec();
        }
    }
    for seg in rest {
        let mut next = base.clone();
        next.push(seg.clone());
        if mods.contains_key(&next) {
            base = next;
        } else {
            break;
        }
    }
    Some(base)
}

/// Follows a module's re-export of `item` to the module that defines it.
fn follow_reexport(c: &Crate, module: Vec<String>, item: Option<&String>) -> Vec<String> {
    let mut m = module;
    for _ in 0..8 {
        match item.and_then(|it| c.reexports.get(&m).and_then(|r| r.get(it))) {
            Some(t) if *t != m => m = t.clone(),
            _ => break,
        }
    }
    m
}

/// One import edge with its evidence.
#[derive(Clone)]
struct Edge {
    to: Vec<String>,
    evidence: String,
}

/// Every path of the form `(crate|super|self)::…` in the code, flattened
/// out of `use` trees, plus the plain `use child::…` paths of `use` statements.
fn paths_in(code: &str) -> Vec<(Vec<String>, bool, bool)> {
    let mut out = Vec::new();
    // `use` statements (groups expanded): (path, is_use, is_public).
    for stmt in use_statements(code) {
        for p in expand_use(&stmt.tree) {
            out.push((p, true, stmt.public));
        }
    }
    // Inline paths in code.
    let b = code.as_bytes();
    for kw in ["crate::", "super::", "self::"] {
        let mut from = 0;
        while let Some(j) = code[from..].find(kw) {
            let i = from + j;
            from = i + kw.len();
            if i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_' || b[i - 1] == b':') {
                continue;
            }
            let mut end = i;
            while end < b.len()
                && (b[end].is_ascii_alphanumeric() || b[end] == b'_' || b[end] == b':')
            {
                end += 1;
            }
            let p: Vec<String> = code[i..end]
                .split("::")
                .filter(|s| !s.is_empty())
                .map(String::from)
                .collect();
            out.push((p, false, false));
        }
    }
    out
}

fn edges(c: &Crate, m: &ModFile) -> Vec<Edge> {
    let mut out = Vec::new();
    for (p, is_use, public) in paths_in(&m.code) {
        let Some(target) = resolve_module(&c.mods, &m.path, &p) else {
            continue;
        };
        // The item named right after the module part of the path.
        let item = item_after(&p, &target, &m.path);
        let to = follow_reexport(c, target, item.as_ref());
        if to == m.path {
            continue;
        }
        // A parent re-exporting (or declaring) its own children is no dependency.
        if m.is_dir_root && is_use && public && to.starts_with(&m.path) {
            continue;
        }
        if out.iter().all(|e: &Edge| e.to != to) {
            out.push(Edge {
                to,
                evidence: p.join("::"),
            });
        }
    }
    out
}

/// The segment after the module prefix of `path` (the item it imports).
fn item_after(path: &[String], target: &[String], from: &[String]) -> Option<String> {
    // Rebuild the absolute segments of the path to count the module part.
    let mut abs: Vec<String> = Vec::new();
    let mut rest = path;
    match path.first().map(String::as_str) {
        Some("crate") => rest = &path[1..],
        Some("self") => {
            abs = from.to_vec();
            rest = &path[1..];
        }
        Some("super") => {
            abs = from.to_vec();
            while rest.first().map(String::as_str) == Some("super") {
                abs.pop();
                rest = &rest[1..];
            }
        }
        _ => abs = from.to_vec(),
    }
    abs.extend(rest.iter().cloned());
    abs.get(target.len()).cloned()
}

fn graph(c: &Crate) -> BTreeMap<Vec<String>, Vec<Edge>> {
    c.mods
        .values()
        .map(|m| (m.path.clone(), edges(c, m)))
        .collect()
}

/// Strongly connected components with more than one module (Tarjan).
fn cycles(g: &BTreeMap<Vec<String>, Vec<Edge>>) -> Vec<Vec<Vec<String>>> {
    struct T<'a> {
        g: &'a BTreeMap<Vec<String>, Vec<Edge>>,
        index: BTreeMap<Vec<String>, usize>,
        low: BTreeMap<Vec<String>, usize>,
        stack: Vec<Vec<String>>,
        on: BTreeSet<Vec<String>>,
        next: usize,
        out: Vec<Vec<Vec<String>>>,
    }
    fn visit(t: &mut T, v: &Vec<String>) {
        t.index.insert(v.clone(), t.next);
        t.low.insert(v.clone(), t.next);
        t.next += 1;
        t.stack.push(v.clone());
        t.on.insert(v.clone());
        let succ: Vec<Vec<String>> = t.g[v].iter().map(|e| e.to.clone()).collect();
        for w in succ {
            if !t.g.contains_key(&w) {
                continue;
            }
            if !t.index.contains_key(&w) {
                visit(t, &w);
                let lw = t.low[&w];
                let lv = t.low.get_mut(v).unwrap();
                *lv = (*lv).min(lw);
            } else if t.on.contains(&w) {
                let iw = t.index[&w];
                let lv = t.low.get_mut(v).unwrap();
                *lv = (*lv).min(iw);
            }
        }
        if t.low[v] == t.index[v] {
            let mut comp = Vec::new();
            loop {
                let w = t.stack.pop().unwrap();
                t.on.remove(&w);
                let done = w == *v;
                comp.push(w);
                if done {
                    break;
                }
            }
            if comp.len() > 1 {
                t.out.push(comp);
            }
        }
    }
    let mut t = T {
        g,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on: BTreeSet::new(),
        next: 0,
        out: Vec::new(),
    };
    for v in g.keys() {
        if !t.index.contains_key(v) {
            visit(&mut t, v);
        }
    }
    t.out
}

fn name(p: &[String]) -> String {
    if p.is_empty() {
        "<root>".into()
    } else {
        p.join("::")
    }
}

fn describe_cycles(c: &Crate, g: &BTreeMap<Vec<String>, Vec<Edge>>, label: &str) -> Vec<String> {
    let mut problems = Vec::new();
    for comp in cycles(g) {
        let set: BTreeSet<_> = comp.iter().cloned().collect();
        let mut lines = Vec::new();
        for v in &comp {
            for e in &g[v] {
                if set.contains(&e.to) {
                    lines.push(format!(
                        "    {} -> {} ({} in {})",
                        name(v),
                        name(&e.to),
                        e.evidence,
                        c.mods[v].file.display()
                    ));
                }
            }
        }
        lines.sort();
        problems.push(format!(
            "{label}: import cycle among {}:\n{}",
            comp.iter().map(|p| name(p)).collect::<Vec<_>>().join(", "),
            lines.join("\n")
        ));
    }
    problems
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn lib_crate() -> Crate {
    let mut c = read_crate(&root().join("src"));
    // The binary (main.rs and cli/) is a crate of its own above the library.
    c.mods
        .retain(|p, m| !(p.first().is_some_and(|s| s == "cli") || m.file.ends_with("main.rs")));
    c
}

#[test]
fn no_module_imports_a_module_that_imports_it_back() {
    let mut problems = Vec::new();
    let lib = lib_crate();
    problems.extend(describe_cycles(&lib, &graph(&lib), "dexbridge (library)"));
    let mut bin = read_crate(&root().join("src"));
    bin.mods
        .retain(|p, m| p.first().is_some_and(|s| s == "cli") || m.file.ends_with("main.rs"));
    problems.extend(describe_cycles(&bin, &graph(&bin), "dexbridge (binary)"));
    for krate in ["robot", "bridge", "datasets"] {
        let c = read_crate(&root().join(krate).join("src"));
        problems.extend(describe_cycles(&c, &graph(&c), krate));
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_application_layers_are_entered_only_from_above() {
    let lib = lib_crate();
    let rank: BTreeMap<&str, u8> = LIB_LAYERS.iter().copied().collect();
    let mut problems = Vec::new();
    for m in lib.mods.values() {
        let Some(top) = m.path.first() else {
            continue;
        };
        let Some(&r) = rank.get(top.as_str()) else {
            problems.push(format!(
                "{}: top-level module `{top}` has no layer in LIB_LAYERS (tests/architecture.rs)",
                m.file.display()
            ));
            continue;
        };
        for e in edges(&lib, m) {
            let Some(to_top) = e.to.first() else {
                continue;
            };
            if to_top == top {
                continue;
            }
            let to_rank = rank.get(to_top.as_str()).copied().unwrap_or(u8::MAX);
            if to_rank >= r {
                problems.push(format!(
                    "{} ({}, layer {r}) imports {} (layer {to_rank}): {}",
                    m.file.display(),
                    top,
                    name(&e.to),
                    e.evidence
                ));
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_simulator_and_trainers_use_the_robot_crate_not_the_transport() {
    let lib = lib_crate();
    let allowed: BTreeMap<&str, &[&str]> = CRATE_RULES.iter().copied().collect();
    let mut problems = Vec::new();
    for m in lib.mods.values() {
        let Some(top) = m.path.first() else {
            continue;
        };
        let ok = allowed.get(top.as_str()).copied().unwrap_or(&[]);
        for krate in OUR_CRATES {
            if find_word(&m.code, krate).is_some() && !ok.contains(krate) {
                problems.push(format!(
                    "{} (`{top}`) uses {krate}; allowed: {ok:?}",
                    m.file.display()
                ));
            }
        }
    }
    for (krate, ok) in CRATE_DEPS {
        let manifest = root().join(krate).join("Cargo.toml");
        let text = std::fs::read_to_string(&manifest).unwrap();
        let doc: toml::Table = text.parse().unwrap();
        for section in ["dependencies", "dev-dependencies", "build-dependencies"] {
            let Some(deps) = doc.get(section).and_then(|d| d.as_table()) else {
                continue;
            };
            for dep in deps.keys() {
                if dep.starts_with("dexbridge") && !ok.contains(&dep.as_str()) {
                    problems.push(format!(
                        "{}: [{section}] {dep} (allowed: {ok:?})",
                        manifest.display()
                    ));
                }
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}
