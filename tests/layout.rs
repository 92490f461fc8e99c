//! The source layout's rules, checked on every crate of the workspace:
//!
//! - no import cycle between files: a file (a module) depends on another
//!   when its code, outside `#[cfg(test)]` items and test files, names a
//!   path into it (`crate::…`, `super::…`, `self::…` or a child module's
//!   name). A file naming one of its own ancestors is how a child reaches
//!   its parent, not an edge;
//! - the coordinator's layers import one way only, as `coordinator/src/lib.rs`
//!   states ([`LAYERS`]);
//! - only the coordinator's `rpc` layer (and the binary, the fixtures and
//!   the fuzz harnesses above it) names `proto`.
//!
//! Paths are read from the parsed token stream, so a path inside a macro
//! call counts; in doc comments, only the paths of intra-doc links
//! (`` [`crate::…`] ``), which name an item as an import does.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use proc_macro2::{Delimiter, TokenStream, TokenTree};
use quote::ToTokens;

/// A module path inside its crate: `["sched", "scheduler"]`.
type Module = Vec<String>;

/// The coordinator's top-level modules and the ones each may import.
const LAYERS: &[(&str, &[&str])] = &[
    ("analysis", &[]),
    ("model", &["analysis"]),
    ("store", &["analysis", "model"]),
    ("error", &["model", "store"]),
    ("query", &["analysis", "model", "store", "error"]),
    ("runtime", &["error"]),
    ("sched", &["analysis", "model", "store", "error", "query"]),
    ("output", &["analysis", "model", "store", "error", "query", "sched"]),
    ("web", &["analysis", "model", "store", "error", "query", "sched", "runtime", "output"]),
    // `rpc::server` mounts `web` on the gRPC listener.
    ("rpc", &["analysis", "model", "store", "error", "query", "sched", "runtime", "web", "output"]),
    ("local_sweep", &["analysis", "model", "store", "error", "query", "sched", "runtime", "web", "rpc", "output"]),
];

/// Top-level modules of the coordinator that sit above every layer: test
/// and fuzzing support, built only for tests and harnesses.
const ABOVE_LAYERS: &[&str] = &["fixture", "fuzzing"];

/// Where the coordinator may name `proto`.
const PROTO_ALLOWED: &[&str] = &["rpc", "fixture", "fuzzing"];

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the crate sits in the workspace").to_path_buf()
}

/// The crate's source files by module, test files and binaries left out.
fn files_of(src: &Path) -> BTreeMap<Module, PathBuf> {
    let mut files = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
            let path = entry.expect("a directory entry").path();
            let rel = path.strip_prefix(src).expect("under src").to_path_buf();
            if rel.starts_with("bin") {
                continue;
            }
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if !name.ends_with(".rs") || name.contains("tests") {
                continue;
            }
            let mut module: Module = rel.with_extension("").iter().map(|s| s.to_string_lossy().into_owned()).collect();
            if matches!(module.last().map(String::as_str), Some("mod" | "lib" | "main")) {
                module.pop();
            }
            files.insert(module, path);
        }
    }
    files
}

/// Whether an attribute list holds `#[cfg(test)]` (alone or in `all(…)`,
/// never under `not(…)`).
fn is_test_only(attrs: &[syn::Attribute]) -> bool {
    fn idents(tokens: TokenStream, out: &mut Vec<String>) {
        for t in tokens {
            match t {
                TokenTree::Ident(i) => out.push(i.to_string()),
                TokenTree::Group(g) => idents(g.stream(), out),
                _ => {}
            }
        }
    }
    attrs.iter().any(|a| {
        let mut words = Vec::new();
        idents(a.meta.to_token_stream(), &mut words);
        words.first().is_some_and(|w| w == "cfg")
            && words.iter().any(|w| w == "test")
            && !words.iter().any(|w| w == "not")
    })
}

/// The file's code as tokens: its items but those only built for tests,
/// without doc comments; and the paths its intra-doc links name.
fn code_of(path: &Path, links: &mut Vec<Vec<String>>) -> TokenStream {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let file = syn::parse_file(&text).unwrap_or_else(|e| panic!("{} does not parse: {e}", path.display()));
    // The file's own doc comment (`//!`) is not an item.
    for attr in file.attrs.iter().filter(|a| a.path().is_ident("doc")) {
        doc_links(&attr.meta.to_token_stream().to_string(), links);
    }
    let mut out = TokenStream::new();
    for item in file.items {
        let attrs = match &item {
            syn::Item::Mod(m) => &m.attrs,
            syn::Item::Fn(f) => &f.attrs,
            syn::Item::Use(u) => &u.attrs,
            syn::Item::Impl(i) => &i.attrs,
            syn::Item::Struct(s) => &s.attrs,
            syn::Item::Enum(e) => &e.attrs,
            syn::Item::Const(c) => &c.attrs,
            syn::Item::Static(s) => &s.attrs,
            syn::Item::Trait(t) => &t.attrs,
            syn::Item::Type(t) => &t.attrs,
            syn::Item::Macro(m) => &m.attrs,
            _ => continue,
        };
        if !is_test_only(attrs) {
            item.to_tokens(&mut out);
        }
    }
    strip_docs(out, links)
}

/// The paths of the intra-doc links in a doc comment's text: `` [`p`] ``
/// whose `p` starts at `crate`, `super` or `self`.
fn doc_links(text: &str, out: &mut Vec<Vec<String>>) {
    for link in text.split("[`").skip(1).filter_map(|rest| rest.split_once("`]").map(|(p, _)| p)) {
        let path: Vec<String> = link.split("::").map(|s| s.trim_end_matches("()").to_owned()).collect();
        let plain = path.iter().all(|s| !s.is_empty() && s.chars().all(|c| c.is_alphanumeric() || c == '_'));
        if plain && path.len() > 1 && matches!(path[0].as_str(), "crate" | "super" | "self") {
            out.push(path);
        }
    }
}

/// `tokens` without `#[doc = …]` attributes, whose links go to `links`.
fn strip_docs(tokens: TokenStream, links: &mut Vec<Vec<String>>) -> TokenStream {
    let trees: Vec<TokenTree> = tokens.into_iter().collect();
    let mut out = Vec::with_capacity(trees.len());
    let mut i = 0;
    while i < trees.len() {
        if let (TokenTree::Punct(p), Some(TokenTree::Group(g))) = (&trees[i], trees.get(i + 1)) {
            let is_doc = p.as_char() == '#'
                && g.delimiter() == Delimiter::Bracket
                && g.stream().into_iter().next().is_some_and(|t| t.to_string() == "doc");
            if is_doc {
                doc_links(&g.stream().to_string(), links);
                i += 2;
                continue;
            }
        }
        out.push(match &trees[i] {
            TokenTree::Group(g) => {
                let mut inner = proc_macro2::Group::new(g.delimiter(), strip_docs(g.stream(), links));
                inner.set_span(g.span());
                TokenTree::Group(inner)
            }
            t => t.clone(),
        });
        i += 1;
    }
    out.into_iter().collect()
}

/// Every path the tokens name, as its segments, `use` groups expanded.
fn paths_in(tokens: TokenStream, out: &mut Vec<Vec<String>>) {
    let trees: Vec<TokenTree> = tokens.into_iter().collect();
    let mut i = 0;
    while i < trees.len() {
        let after_colons = i >= 2 && is_colons(&trees, i - 2);
        match &trees[i] {
            TokenTree::Ident(id) if !after_colons && is_colons(&trees, i + 1) => {
                i = read_path(&trees, i, vec![id.to_string()], out);
            }
            TokenTree::Group(g) => {
                paths_in(g.stream(), out);
                i += 1;
            }
            _ => i += 1,
        }
    }
}

/// Whether `trees[i]` and `trees[i + 1]` are `::`.
fn is_colons(trees: &[TokenTree], i: usize) -> bool {
    matches!((trees.get(i), trees.get(i + 1)), (Some(TokenTree::Punct(a)), Some(TokenTree::Punct(b))) if a.as_char() == ':' && b.as_char() == ':')
}

/// Reads the path whose first segment is at `trees[start]`; returns the
/// index after it.
fn read_path(trees: &[TokenTree], start: usize, mut path: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
    let mut i = start + 1;
    while is_colons(trees, i) {
        match trees.get(i + 2) {
            Some(TokenTree::Ident(id)) => {
                path.push(id.to_string());
                i += 3;
            }
            Some(TokenTree::Group(g)) if g.delimiter() == Delimiter::Brace => {
                for part in split_commas(g.stream()) {
                    let part: Vec<TokenTree> = part.into_iter().collect();
                    match part.first() {
                        Some(TokenTree::Ident(id)) if id == "self" => out.push(path.clone()),
                        Some(TokenTree::Ident(id)) => {
                            read_path(&part, 0, [path.clone(), vec![id.to_string()]].concat(), out);
                        }
                        _ => out.push(path.clone()),
                    }
                }
                return i + 3;
            }
            _ => break,
        }
    }
    out.push(path);
    i
}

fn split_commas(tokens: TokenStream) -> Vec<TokenStream> {
    let mut parts = vec![TokenStream::new()];
    for t in tokens {
        match &t {
            TokenTree::Punct(p) if p.as_char() == ',' => parts.push(TokenStream::new()),
            _ => parts.last_mut().expect("one part at least").extend([t]),
        }
    }
    parts
}

/// The file a path names from `module`, if it names one of this crate.
fn resolve(files: &BTreeMap<Module, PathBuf>, module: &Module, path: &[String]) -> Option<Module> {
    let mut full: Module = match path.first().map(String::as_str) {
        Some("crate") => vec![],
        Some("self") => module.clone(),
        Some("super") => module.clone(),
        _ => module.clone(),
    };
    let mut rest = path;
    if rest.first().is_some_and(|s| s == "crate" || s == "self") {
        rest = &rest[1..];
    }
    while rest.first().is_some_and(|s| s == "super") {
        full.pop()?;
        rest = &rest[1..];
    }
    let relative_to_self = !matches!(path.first().map(String::as_str), Some("crate" | "self" | "super"));
    if relative_to_self {
        // A bare first segment names a child module, or something else.
        let child = [module.clone(), vec![rest.first()?.clone()]].concat();
        if !files.contains_key(&child) {
            return None;
        }
    }
    full.extend(rest.iter().cloned());
    (1..=full.len()).rev().map(|n| full[..n].to_vec()).find(|m| files.contains_key(m))
}

struct Crate {
    files: BTreeMap<Module, PathBuf>,
    edges: BTreeMap<Module, BTreeSet<Module>>,
    /// The paths each file names that start at `proto`.
    proto: BTreeMap<Module, usize>,
}

fn read_crate(name: &str) -> Crate {
    let files = files_of(&workspace().join(name).join("src"));
    let (mut edges, mut proto) = (BTreeMap::new(), BTreeMap::new());
    for (module, path) in &files {
        let mut paths = Vec::new();
        let code = code_of(path, &mut paths);
        paths_in(code, &mut paths);
        let named: &mut BTreeSet<Module> = edges.entry(module.clone()).or_default();
        for p in &paths {
            if p.first().is_some_and(|s| s == "proto") {
                *proto.entry(module.clone()).or_insert(0) += 1;
            }
            if let Some(target) = resolve(&files, module, p) {
                let is_ancestor = module.starts_with(&target);
                if !is_ancestor {
                    named.insert(target);
                }
            }
        }
    }
    Crate { files, edges, proto }
}

fn show(m: &Module) -> String {
    if m.is_empty() {
        "lib".into()
    } else {
        m.join("/")
    }
}

/// The cycles among the files, each as the modules along it.
fn cycles(edges: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<String> {
    fn visit(
        u: &Module,
        edges: &BTreeMap<Module, BTreeSet<Module>>,
        state: &mut BTreeMap<Module, u8>,
        stack: &mut Vec<Module>,
        found: &mut Vec<String>,
    ) {
        state.insert(u.clone(), 1);
        stack.push(u.clone());
        for v in edges.get(u).into_iter().flatten() {
            match state.get(v) {
                Some(1) => {
                    let from = stack.iter().position(|m| m == v).expect("on the stack");
                    let ring: Vec<String> = stack[from..].iter().chain([v]).map(show).collect();
                    found.push(ring.join(" -> "));
                }
                None => visit(v, edges, state, stack, found),
                _ => {}
            }
        }
        stack.pop();
        state.insert(u.clone(), 2);
    }
    let (mut state, mut stack, mut found) = (BTreeMap::new(), Vec::new(), Vec::new());
    for u in edges.keys() {
        if !state.contains_key(u) {
            visit(u, edges, &mut state, &mut stack, &mut found);
        }
    }
    found
}

const CRATES: &[&str] = &["coordinator", "worker", "sim-core", "proto"];

#[test]
fn no_crate_has_an_import_cycle_between_files() {
    let mut found = Vec::new();
    for name in CRATES {
        let c = read_crate(name);
        assert!(c.files.len() > 3, "{name}: only {} files found", c.files.len());
        found.extend(cycles(&c.edges).into_iter().map(|ring| format!("{name}: {ring}")));
    }
    assert!(found.is_empty(), "import cycles between files:\n{}", found.join("\n"));
}

#[test]
fn the_coordinators_layers_import_one_way() {
    let c = read_crate("coordinator");
    let layer = |m: &Module| m.first().cloned().unwrap_or_default();
    let mut wrong = Vec::new();
    for (from, targets) in &c.edges {
        let top = layer(from);
        if from.is_empty() || ABOVE_LAYERS.contains(&top.as_str()) {
            continue;
        }
        let Some((_, allowed)) = LAYERS.iter().find(|(l, _)| *l == top) else {
            wrong.push(format!("{}: top-level module `{top}` is in no layer of LAYERS", show(from)));
            continue;
        };
        for to in targets {
            let other = layer(to);
            if other != top && !allowed.contains(&other.as_str()) {
                wrong.push(format!("{} imports {} (`{top}` may import {allowed:?})", show(from), show(to)));
            }
        }
    }
    assert!(wrong.is_empty(), "imports against the layers:\n{}", wrong.join("\n"));
    // Every top-level module is placed, so a new one cannot slip past.
    let lib = std::fs::read_to_string(workspace().join("coordinator/src/lib.rs")).expect("lib.rs");
    for (l, _) in LAYERS {
        assert!(lib.contains(&format!("[`{l}`]")), "lib.rs does not describe the layer `{l}`");
    }
}

#[test]
fn only_rpc_names_proto_in_the_coordinator() {
    let c = read_crate("coordinator");
    let named: Vec<String> = c
        .proto
        .iter()
        .filter(|(m, _)| !m.first().is_some_and(|top| PROTO_ALLOWED.contains(&top.as_str())))
        .map(|(m, n)| format!("{} ({n} paths)", show(m)))
        .collect();
    assert!(named.is_empty(), "proto named outside rpc: {}", named.join(", "));
    assert!(c.proto.keys().any(|m| m.first().is_some_and(|t| t == "rpc")), "the check reads no proto path at all");
}

/// The checker itself, on made-up files: a cycle through a `use` group and
/// a macro call is found, and a child naming its parent is not one.
#[test]
fn the_checker_finds_cycles_in_use_groups_and_macros() {
    let mut paths = Vec::new();
    let code: TokenStream =
        "use crate::{a::{self, X}, b::Y}; fn f() { assert!(matches!(x, super::c::Z)); }".parse().expect("tokens");
    paths_in(code, &mut paths);
    doc_links("see [`crate::b::Y`] and [`Vec`], not `crate::d::e`", &mut paths);
    assert_eq!(paths.last(), Some(&vec!["crate".to_string(), "b".into(), "Y".into()]));
    let files: BTreeMap<Module, PathBuf> =
        [vec!["a".to_string()], vec!["b".into()], vec!["d".into()], vec!["d".into(), "c".into()]]
            .into_iter()
            .map(|m| (m, PathBuf::new()))
            .collect();
    let from = vec!["d".to_string(), "e".into()];
    let got: BTreeSet<Module> = paths.iter().filter_map(|p| resolve(&files, &from, p)).collect();
    let want: BTreeSet<Module> = [vec!["a".to_string()], vec!["b".into()], vec!["d".into(), "c".into()]].into();
    assert_eq!(got, want);
    let ring = |pairs: &[(&str, &str)]| -> BTreeMap<Module, BTreeSet<Module>> {
        let mut e: BTreeMap<Module, BTreeSet<Module>> = BTreeMap::new();
        for (a, b) in pairs {
            e.entry(vec![a.to_string()]).or_default().insert(vec![b.to_string()]);
            e.entry(vec![b.to_string()]).or_default();
        }
        e
    };
    assert_eq!(cycles(&ring(&[("a", "b"), ("b", "c"), ("c", "a")])), vec!["a -> b -> c -> a".to_string()]);
    assert!(cycles(&ring(&[("a", "b"), ("b", "c"), ("a", "c")])).is_empty());
}
