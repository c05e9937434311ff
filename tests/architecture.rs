//! The tree is the architecture: a module of the library imports only modules at its own level
//! or below (the *Layout* of `src/lib.rs`). Checked over every `crate::` path in `src/`.

use std::path::{Path, PathBuf};

/// The levels of the top-level modules, lowest first.
const LEVELS: &[(&str, u32)] = &[
    ("model", 1),
    ("formats", 2),
    ("telemetry", 2),
    ("layers", 3),
    ("service", 4),
    ("grpc", 5),
    ("shm", 5),
    ("client", 6),
    ("apps", 7),
];

fn level(module: &str) -> Option<u32> {
    LEVELS.iter().find(|(m, _)| *m == module).map(|(_, l)| *l)
}

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// Every `crate::NAME` in `text` (outside comments).
fn imports(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            let after = &rest[i + "crate::".len()..];
            let name: String = after
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            out.push(name);
            rest = &after[1.min(after.len())..];
        }
    }
    out
}

#[test]
fn no_module_imports_one_above_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut all = Vec::new();
    files(&src, &mut all);
    let mut wrong = Vec::new();
    let mut checked = 0;
    for f in &all {
        let rel = f.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let top = top.trim_end_matches(".rs");
        // the binary (main.rs, cli/) may use everything; lib.rs only declares
        let Some(mine) = level(top) else { continue };
        checked += 1;
        for name in imports(&std::fs::read_to_string(f).unwrap()) {
            match level(&name) {
                Some(theirs) if theirs > mine => {
                    wrong.push(format!("{} imports crate::{name}", rel.display()))
                }
                Some(_) => {}
                None => wrong.push(format!("{} imports unknown crate::{name}", rel.display())),
            }
        }
    }
    assert!(checked > 50, "only {checked} files checked");
    assert!(
        wrong.is_empty(),
        "imports against the layering:\n{}",
        wrong.join("\n")
    );
}

#[test]
fn the_check_sees_an_upward_import() {
    assert_eq!(
        imports("use crate::service::Registry; // crate::apps"),
        ["service"]
    );
    assert!(level("model") < level("grpc"));
}
