//! The layer check: no module of `control/src` or of `server/src` may reach itself again through
//! `crate::` paths (issue 19). Each source file is a module (`a/mod.rs` is `a`, `a/b.rs` is `a::b`);
//! every `use crate::…` tree and every inline `crate::…` path outside comments and string literals
//! is an edge to the longest module prefix it names. A cycle is a strongly connected component of
//! more than one module; the test fails naming every cycle that is not in [`KNOWN_CYCLES`], and
//! every entry of that list that no longer exists (so the list only shrinks).
//!
//! `super::` paths are not edges: a child module using its parent's items is how a module is split
//! into files; a parent reaching into a child by `crate::` is an edge like any other.
//!
//! Two more rules of issue 19 are checked on the same files: no source file of either crate is over
//! 800 lines, and no `Result<_, String>` is left in `control/src` (its errors are typed).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Cycles tolerated for a while, each named by its crate and its modules (sorted); the test fails
/// on a stale entry. Empty since issue 19: a new cycle is a failure, not an entry here.
const KNOWN_CYCLES: &[(&str, &[&str])] = &[];

#[test]
fn no_module_reaches_itself_through_crate_paths() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut problems = Vec::new();
    let mut seen = BTreeSet::new();
    for (krate, src) in [("control", "control/src"), ("server", "server/src")] {
        let graph = module_graph(&root.join(src));
        assert!(
            graph.len() > 10,
            "{krate}: only {} modules found in {src}",
            graph.len()
        );
        for cycle in cycles(&graph) {
            let names: Vec<&str> = cycle.iter().map(String::as_str).collect();
            let known = KNOWN_CYCLES
                .iter()
                .any(|(k, c)| *k == krate && c.iter().copied().eq(names.iter().copied()));
            if known {
                seen.insert((krate, names.join(" ")));
            } else {
                problems.push(format!(
                    "{krate}: import cycle {}",
                    describe_cycle(&graph, &cycle)
                ));
            }
        }
    }
    for (krate, c) in KNOWN_CYCLES {
        if !seen.contains(&(*krate, c.join(" "))) {
            problems.push(format!(
                "{krate}: the allowed cycle {c:?} no longer exists: remove it from KNOWN_CYCLES"
            ));
        }
    }
    assert!(problems.is_empty(), "\n{}", problems.join("\n"));
}

/// The checker itself: a `use` tree with groups, renames and globs, an inline path, and paths in
/// comments and strings that are not edges.
#[test]
fn edges_come_from_use_trees_and_inline_paths_only() {
    let modules: BTreeSet<String> = ["a", "a::b", "c", "d", "e", "f", "g", "g::h", "g::i"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let text = r#"
        //! See [`crate::f::Thing`].
        use crate::{a::b::{X, Y as Z}, c::*};
        use crate::d;
        fn g() { let s = "crate::e::nothing"; crate::e::call(); /* crate::f::no */ }
        pub(crate) fn h() {}
        macro_rules! m { () => { $crate::f::x() } }
        use super::i::Y;
        use super::Parent;
        use self::local::Z;
        #[cfg(test)]
        mod tests { use super::*; use crate::g::h::Own; }
    "#;
    let got = edges_of(text, "g::h", &modules);
    let want: BTreeSet<String> = ["a::b", "c", "d", "e", "g::i"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(got, want);
    // A cycle of three and a node off it.
    let mut g = BTreeMap::new();
    g.insert("x".to_string(), set(&["y"]));
    g.insert("y".to_string(), set(&["z"]));
    g.insert("z".to_string(), set(&["x", "w"]));
    g.insert("w".to_string(), set(&[]));
    assert_eq!(cycles(&g), vec![vec!["x", "y", "z"]]);
    assert_eq!(describe_cycle(&g, &cycles(&g)[0]), "x → y → z → x");
}

fn set(names: &[&str]) -> BTreeSet<String> {
    names.iter().map(|s| s.to_string()).collect()
}

type Graph = BTreeMap<String, BTreeSet<String>>;

/// Every module of a crate's source directory and the modules it names by `crate::` paths.
fn module_graph(src: &Path) -> Graph {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeMap<String, PathBuf> = files
        .iter()
        .filter_map(|f| module_name(src, f).map(|m| (m, f.clone())))
        .collect();
    let names: BTreeSet<String> = modules.keys().cloned().collect();
    modules
        .iter()
        .map(|(m, f)| {
            let text = std::fs::read_to_string(f).expect("read a source file");
            (m.clone(), edges_of(&text, m, &names))
        })
        .collect()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("read a source directory") {
        let p = entry.expect("a directory entry").path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// `lib.rs` is the crate root (`crate`); `main.rs` and `bin/` are other crates and left out.
fn module_name(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).ok()?;
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop()?;
    if parts.is_empty() && last == "main.rs" || parts.first().is_some_and(|p| p == "bin") {
        return None;
    }
    let stem = last.trim_end_matches(".rs");
    if stem != "mod" && stem != "lib" {
        parts.push(stem.to_string());
    }
    Some(if parts.is_empty() {
        "crate".to_string()
    } else {
        parts.join("::")
    })
}

/// The modules `text` (the source of module `this`) names by `crate::`, `super::` and `self::`
/// paths: the longest prefix of each path that is a module, or the crate root; `this` and its
/// ancestors left out.
fn edges_of(text: &str, this: &str, modules: &BTreeSet<String>) -> BTreeSet<String> {
    let code = strip_comments_and_strings(text);
    let b = code.as_bytes();
    let here: Vec<String> = if this == "crate" {
        vec![]
    } else {
        this.split("::").map(str::to_string).collect()
    };
    // Inline modules (`mod tests { … }`) the scan is inside: `super::` in one is the file's module.
    let mut braces: Vec<Option<String>> = Vec::new();
    let mut paths = Vec::new();
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'{' => {
                braces.push(inline_mod_before(&code, i));
                i += 1;
                continue;
            }
            b'}' => {
                braces.pop();
                i += 1;
                continue;
            }
            _ => {}
        }
        let at_word = i == 0 || !(is_ident(b[i - 1]) || b[i - 1] == b'$' || b[i - 1] == b':');
        let base = ["crate::", "super::", "self::"]
            .into_iter()
            .find(|k| at_word && code[i..].starts_with(k));
        let Some(keyword) = base else {
            i += 1;
            continue;
        };
        let prefix = if keyword == "crate::" {
            vec![]
        } else {
            let mut p = here.clone();
            p.extend(braces.iter().flatten().cloned());
            if keyword == "super::" {
                p.pop();
            }
            p
        };
        let (end, found) = use_tree(&code, i + keyword.len(), prefix);
        paths.extend(found);
        i = end.max(i + keyword.len());
    }
    paths
        .into_iter()
        .map(|p| {
            (1..=p.len())
                .rev()
                .map(|n| p[..n].join("::"))
                .find(|m| modules.contains(m))
                .unwrap_or_else(|| "crate".to_string())
        })
        .filter(|m| {
            let ancestor = m == "crate" || m == this || this.starts_with(&format!("{m}::"));
            !ancestor
        })
        .collect()
}

/// The name of the inline module whose body opens at the brace at `brace` (`mod name {`), if it is
/// one.
fn inline_mod_before(code: &str, brace: usize) -> Option<String> {
    let before = code[..brace].trim_end();
    let name_start = before
        .rfind(|c: char| !(c == '_' || c.is_ascii_alphanumeric()))
        .map_or(0, |k| k + 1);
    let name = &before[name_start..];
    let rest = before[..name_start].trim_end();
    let is_mod = rest.ends_with("mod")
        && rest[..rest.len() - 3]
            .chars()
            .next_back()
            .is_none_or(|c| !(c == '_' || c.is_ascii_alphanumeric()));
    (is_mod && !name.is_empty()).then(|| name.to_string())
}

/// Parses a use tree (or a plain path) at `i`: `a::b`, `a::{b, c::{d}}`, `a::*`, `a as b`. Returns
/// where it ended and every path it names (with `prefix` in front).
fn use_tree(code: &str, mut i: usize, prefix: Vec<String>) -> (usize, Vec<Vec<String>>) {
    let b = code.as_bytes();
    let skip_ws = |mut i: usize| {
        while i < b.len() && b[i].is_ascii_whitespace() {
            i += 1;
        }
        i
    };
    let mut path = prefix;
    loop {
        i = skip_ws(i);
        if i < b.len() && b[i] == b'{' {
            let mut out = Vec::new();
            i += 1;
            loop {
                i = skip_ws(i);
                if i >= b.len() {
                    return (i, out);
                }
                if b[i] == b'}' {
                    return (i + 1, out);
                }
                if b[i] == b',' {
                    i += 1;
                    continue;
                }
                let (end, found) = use_tree(code, i, path.clone());
                out.extend(found);
                if end == i {
                    // Not a tree (malformed): stop rather than loop.
                    return (i, out);
                }
                i = end;
            }
        }
        let start = i;
        while i < b.len() && (b[i] == b'_' || b[i].is_ascii_alphanumeric()) {
            i += 1;
        }
        if i > start {
            match &code[start..i] {
                "self" => {}
                "super" => {
                    path.pop();
                }
                seg => path.push(seg.to_string()),
            }
        } else if i < b.len() && b[i] == b'*' {
            i += 1;
        }
        if code[i..].starts_with("::") {
            i += 2;
            continue;
        }
        return (i, if path.is_empty() { vec![] } else { vec![path] });
    }
}

/// The text with comments and the insides of string and char literals blanked (lengths kept).
fn strip_comments_and_strings(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            while i < b.len() && b[i] != b'\n' {
                out.push(b' ');
                i += 1;
            }
        } else if b[i..].starts_with(b"/*") {
            let mut depth = 0;
            while i < b.len() {
                if b[i..].starts_with(b"/*") {
                    depth += 1;
                    out.extend_from_slice(b"  ");
                    i += 2;
                } else if b[i..].starts_with(b"*/") {
                    depth -= 1;
                    out.extend_from_slice(b"  ");
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    out.push(b' ');
                    i += 1;
                }
            }
        } else if b[i] == b'r' && (b[i..].starts_with(b"r\"") || b[i..].starts_with(b"r#")) {
            // Raw string: r"…", r#"…"#, …
            let mut j = i + 1;
            let mut hashes = 0;
            while j < b.len() && b[j] == b'#' {
                hashes += 1;
                j += 1;
            }
            if j < b.len() && b[j] == b'"' && (i == 0 || !is_ident(b[i - 1])) {
                let mut close = vec![b'"'];
                close.extend(std::iter::repeat_n(b'#', hashes));
                let end = text[j + 1..]
                    .find(std::str::from_utf8(&close).expect("ascii"))
                    .map_or(b.len(), |k| j + 1 + k + close.len());
                out.extend(std::iter::repeat_n(b' ', end - i));
                i = end;
            } else {
                out.push(b[i]);
                i += 1;
            }
        } else if b[i] == b'"' {
            out.push(b' ');
            i += 1;
            while i < b.len() && b[i] != b'"' {
                let n = if b[i] == b'\\' { 2 } else { 1 };
                for _ in 0..n.min(b.len() - i) {
                    out.push(if b[i] == b'\n' { b'\n' } else { b' ' });
                    i += 1;
                }
            }
            out.push(b' ');
            i += 1;
        } else if b[i] == b'\'' && char_literal_len(&b[i..]).is_some() {
            let n = char_literal_len(&b[i..]).expect("checked");
            out.extend(std::iter::repeat_n(b' ', n));
            i += n;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    out.truncate(b.len());
    String::from_utf8_lossy(&out).into_owned()
}

fn is_ident(c: u8) -> bool {
    c == b'_' || c.is_ascii_alphanumeric()
}

/// The length of a char literal at the start of `b` (`'a'`, `'\n'`, `'"'`), or `None` for a
/// lifetime.
fn char_literal_len(b: &[u8]) -> Option<usize> {
    if b.len() >= 4 && b[1] == b'\\' {
        let close = b[2..].iter().position(|&c| c == b'\'')?;
        return Some(close + 3);
    }
    // One character, possibly multi-byte UTF-8.
    let len = match b.get(1)? {
        c if *c < 0x80 => 1,
        c if *c >= 0xF0 => 4,
        c if *c >= 0xE0 => 3,
        _ => 2,
    };
    (b.get(1 + len) == Some(&b'\'')).then_some(len + 2)
}

/// The strongly connected components of more than one module (Tarjan), each sorted, in order.
fn cycles(g: &Graph) -> Vec<Vec<String>> {
    struct Tarjan<'a> {
        g: &'a Graph,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        on_stack: BTreeSet<&'a str>,
        out: Vec<Vec<String>>,
    }
    impl<'a> Tarjan<'a> {
        fn visit(&mut self, v: &'a str) {
            let n = self.index.len();
            self.index.insert(v, n);
            self.low.insert(v, n);
            self.stack.push(v);
            self.on_stack.insert(v);
            for w in self.g.get(v).into_iter().flatten() {
                let w = w.as_str();
                if !self.g.contains_key(w) {
                    continue;
                }
                if !self.index.contains_key(w) {
                    self.visit(w);
                    let lw = self.low[w];
                    let lv = self.low.get_mut(v).expect("visited");
                    *lv = (*lv).min(lw);
                } else if self.on_stack.contains(w) {
                    let iw = self.index[w];
                    let lv = self.low.get_mut(v).expect("visited");
                    *lv = (*lv).min(iw);
                }
            }
            if self.low[v] == self.index[v] {
                let mut scc = Vec::new();
                while let Some(w) = self.stack.pop() {
                    self.on_stack.remove(w);
                    scc.push(w.to_string());
                    if w == v {
                        break;
                    }
                }
                if scc.len() > 1 {
                    scc.sort();
                    self.out.push(scc);
                }
            }
        }
    }
    let mut t = Tarjan {
        g,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on_stack: BTreeSet::new(),
        out: Vec::new(),
    };
    for v in g.keys() {
        if !t.index.contains_key(v.as_str()) {
            t.visit(v);
        }
    }
    t.out.sort();
    t.out
}

/// One closed path through a cycle's modules, from its first (sorted) module: `a → b → a`.
fn describe_cycle(g: &Graph, scc: &[String]) -> String {
    let members: BTreeSet<&str> = scc.iter().map(String::as_str).collect();
    let start = scc[0].as_str();
    // Breadth-first from the start back to it, inside the component.
    let mut prev: BTreeMap<&str, &str> = BTreeMap::new();
    let mut queue = std::collections::VecDeque::from([start]);
    let mut back_from = None;
    while let Some(v) = queue.pop_front() {
        for w in g[v].iter().map(String::as_str) {
            if !members.contains(w) {
                continue;
            }
            if w == start {
                back_from = Some(v);
                queue.clear();
                break;
            }
            if !prev.contains_key(w) {
                prev.insert(w, v);
                queue.push_back(w);
            }
        }
    }
    let mut path = vec![start];
    let mut v = back_from.expect("a cycle returns to its start");
    while v != start {
        path.push(v);
        v = prev[v];
    }
    path[1..].reverse();
    path.push(start);
    let mut s = path.join(" → ");
    if scc.len() > path.len() - 1 {
        s.push_str(&format!(" (component: {})", scc.join(", ")));
    }
    s
}

/// The longest a source file of `control/src` or `server/src` may be (issue 19).
const MAX_FILE_LINES: usize = 800;

#[test]
fn no_source_file_is_over_800_lines() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut too_long = Vec::new();
    let mut count = 0;
    for src in ["control/src", "server/src"] {
        let mut files = Vec::new();
        rust_files(&root.join(src), &mut files);
        for f in files {
            count += 1;
            let lines = std::fs::read_to_string(&f)
                .expect("read a source file")
                .lines()
                .count();
            if lines > MAX_FILE_LINES {
                let name = f.strip_prefix(&root).unwrap_or(&f).display().to_string();
                too_long.push(format!("{name}: {lines} lines (at most {MAX_FILE_LINES})"));
            }
        }
    }
    assert!(count > 50, "only {count} source files found");
    assert!(too_long.is_empty(), "\n{}", too_long.join("\n"));
}

/// Every `Result<T, String>` (`String` as the error type, written on one line or several) in
/// `control/src`: the library's errors are typed (thiserror enums that carry the field, the value,
/// the file...), and a caller that wants text calls `to_string` (issue 19).
#[test]
fn control_has_no_string_errors() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&root, &mut files);
    let mut found = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).expect("read a source file");
        for line in string_errors(&text) {
            let name = f.strip_prefix(&root).unwrap_or(f).display();
            found.push(format!("control/src/{name}:{line}: Result<_, String>"));
        }
    }
    assert!(files.len() > 50, "only {} source files found", files.len());
    assert!(found.is_empty(), "\n{}", found.join("\n"));
}

/// The lines (1-based) of `text` where a `Result<…>` whose last type argument is `String` opens;
/// comments and string literals are left out.
fn string_errors(text: &str) -> Vec<usize> {
    let code = strip_comments_and_strings(text);
    let b = code.as_bytes();
    let mut lines = Vec::new();
    let mut from = 0;
    while let Some(k) = code[from..].find("Result<") {
        let start = from + k;
        from = start + "Result<".len();
        let ident_before = code[..start]
            .chars()
            .next_back()
            .is_some_and(|c| c.is_alphanumeric() || c == '_');
        if ident_before {
            continue; // `MyResult<`, `io_result<`: not this type
        }
        // The top-level arguments, up to the matching `>` (`->` inside is no bracket).
        let (mut depth, mut i, mut commas) = (1usize, from, vec![from]);
        while i < b.len() && depth > 0 {
            match b[i] {
                b'<' | b'(' | b'[' => depth += 1,
                b'>' if i > 0 && b[i - 1] == b'-' => {}
                b'>' | b')' | b']' => depth -= 1,
                b',' if depth == 1 => commas.push(i + 1),
                _ => {}
            }
            i += 1;
        }
        if depth > 0 {
            continue; // unbalanced
        }
        commas.push(i);
        let args: Vec<String> = commas
            .windows(2)
            .map(|w| {
                code[w[0]..w[1] - 1]
                    .chars()
                    .filter(|c| !c.is_whitespace())
                    .collect()
            })
            .filter(|a: &String| !a.is_empty()) // a trailing comma
            .collect();
        if args.len() < 2 {
            continue; // one argument (`io::Result<T>`)
        }
        let err = args[args.len() - 1].as_str();
        if matches!(
            err,
            "String" | "std::string::String" | "alloc::string::String"
        ) {
            lines.push(code[..start].matches('\n').count() + 1);
        }
    }
    lines
}

/// The checker itself: one-line and multi-line signatures, nested types, a type alias; not an
/// `io::Result`, a `String` inside the value, a string error in a comment or a literal.
#[test]
fn string_errors_are_found_however_they_are_written() {
    let text = r#"
        fn a() -> Result<(), String> {}
        fn b() -> Result<
            Vec<(u8, String)>,
            String,
        > {}
        type C = std::result::Result<Box<dyn Fn(u8) -> u8>, std::string::String>;
        fn ok1() -> std::io::Result<String> {}
        fn ok2() -> Result<String, MyError> {}
        fn ok3() -> MyResult<u8, String> {}
        // fn no() -> Result<(), String>
        const S: &str = "Result<(), String>";
        let v: Vec<Result<Vec<u8>, String>> = Vec::new();
    "#;
    assert_eq!(string_errors(text), vec![2, 3, 7, 13]);
}
