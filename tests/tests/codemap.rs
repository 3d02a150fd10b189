//! ARCHITECTURE.md's codemap against the code: its crate table's "depends on" column is
//! the workspace's own graph of normal dependencies (from `cargo metadata`), every crate
//! has a row, and every source file of a crate, and every integration test, is named in
//! that crate's entry of the file list. A crate, an edge or a file added without the map
//! fails here.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use vocam_tests::repo;

/// A workspace crate: its folder (relative to the repository) and the workspace crates it
/// depends on (normal dependencies).
struct Crate {
    dir: String,
    depends_on: BTreeSet<String>,
}

fn workspace() -> BTreeMap<String, Crate> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--no-deps",
            "--offline",
            "--format-version",
            "1",
        ])
        .current_dir(repo())
        .output()
        .expect("running cargo metadata");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let root = repo().canonicalize().unwrap();
    let packages = meta["packages"].as_array().unwrap();
    let names: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    packages
        .iter()
        .map(|p| {
            let manifest = PathBuf::from(p["manifest_path"].as_str().unwrap());
            let dir = manifest.parent().unwrap().strip_prefix(&root).unwrap();
            let depends_on = p["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| d["kind"].is_null())
                .map(|d| d["name"].as_str().unwrap().to_string())
                .filter(|n| names.contains(n))
                .collect();
            let name = p["name"].as_str().unwrap().to_string();
            let dir = format!("{}/", dir.display());
            (name, Crate { dir, depends_on })
        })
        .collect()
}

fn architecture() -> String {
    std::fs::read_to_string(repo().join("ARCHITECTURE.md")).unwrap()
}

/// `text` without what stands in parentheses (the table's notes on why an edge exists).
fn without_notes(text: &str) -> String {
    let (mut out, mut depth) = (String::new(), 0);
    for c in text.chars() {
        match c {
            '(' => depth += 1,
            ')' => depth -= 1,
            _ if depth == 0 => out.push(c),
            _ => {}
        }
    }
    out
}

/// The crate table's rows: crate name (the first `code` of the first cell) and the names
/// its last cell lists.
fn table() -> BTreeMap<String, BTreeSet<String>> {
    let text = architecture();
    let mut rows = BTreeMap::new();
    for line in text.lines().filter(|l| l.starts_with("| `")) {
        let cells: Vec<&str> = line.trim_matches('|').split(" | ").collect();
        let name = cells[0].split('`').nth(1).unwrap().to_string();
        let listed = without_notes(cells.last().unwrap())
            .split(',')
            .map(|d| d.trim().trim_matches('`').to_string())
            .filter(|d| !d.is_empty() && d != "-")
            .collect();
        rows.insert(name, listed);
    }
    rows
}

#[test]
fn the_crate_table_is_the_workspaces_dependency_graph() {
    let crates = workspace();
    let rows = table();
    let mut wrong = Vec::new();
    for (name, c) in &crates {
        match rows.get(name) {
            None => wrong.push(format!("{name}: no row")),
            Some(listed) if *listed != c.depends_on => wrong.push(format!(
                "{name}: the table says {listed:?}, Cargo.toml {:?}",
                c.depends_on
            )),
            Some(_) => {}
        }
    }
    for name in rows.keys().filter(|n| !crates.contains_key(*n)) {
        wrong.push(format!("{name}: a row, but no such crate"));
    }
    assert!(
        wrong.is_empty(),
        "ARCHITECTURE.md's crate table:\n{}",
        wrong.join("\n")
    );
}

/// The file list's entry of each folder: from its "- `folder/`:" line to the next entry.
fn file_list() -> BTreeMap<String, String> {
    let text = architecture();
    let mut entries = BTreeMap::new();
    let mut current: Option<(String, String)> = None;
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("- `") {
            if let Some((done, body)) = current.take() {
                entries.insert(done, body);
            }
            if let Some((folder, _)) = rest.split_once('`')
                && folder.ends_with('/')
            {
                current = Some((folder.to_string(), line.to_string()));
            }
        } else if line.starts_with("#") || line.is_empty() {
            if let Some((done, body)) = current.take() {
                entries.insert(done, body);
            }
        } else if let Some((_, body)) = &mut current {
            body.push('\n');
            body.push_str(line);
        }
    }
    if let Some((done, body)) = current {
        entries.insert(done, body);
    }
    entries
}

/// The `.rs` files under `dir`, relative to it.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(read) = std::fs::read_dir(dir) else {
        return out;
    };
    for entry in read.map(Result::unwrap) {
        let path = entry.path();
        if path.is_dir() {
            out.extend(
                rust_files(&path)
                    .into_iter()
                    .map(|p| Path::new(&entry.file_name()).join(p)),
            );
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(PathBuf::from(entry.file_name()));
        }
    }
    out
}

#[test]
fn every_source_file_and_integration_test_is_in_the_file_list() {
    let entries = file_list();
    let mut missing = Vec::new();
    for (name, c) in workspace() {
        let Some(entry) = entries.get(&c.dir) else {
            missing.push(format!("{name}: no entry for {}", c.dir));
            continue;
        };
        let mut files: Vec<PathBuf> = rust_files(&repo().join(&c.dir).join("src"));
        if c.dir == "tests/" {
            files.extend(rust_files(&repo().join("tests/tests")));
        }
        for file in files {
            let file_name = file.file_name().unwrap().to_string_lossy().into_owned();
            // The crate root and a binary's entry are the entry itself.
            if file.parent() == Some(Path::new("")) && ["lib.rs", "main.rs"].contains(&&*file_name)
            {
                continue;
            }
            let stem = file.file_stem().unwrap().to_string_lossy().into_owned();
            let named = entry.contains(&format!("`{file_name}`"))
                || entry.contains(&format!("{file_name}`"))
                || entry.contains(&format!("`{stem}`"))
                || entry.contains(&format!("`{stem} "))
                || entry.contains(&format!("`{stem}(`"))
                || entry.contains(&format!(" {file_name}"));
            if !named {
                missing.push(format!("{}{}", c.dir, file.display()));
            }
        }
    }
    assert!(
        missing.is_empty(),
        "not in ARCHITECTURE.md's file list (its crate's entry):\n{}",
        missing.join("\n")
    );
}
