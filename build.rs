//! Stamps the binary with the git commit it was built from
//! (`PARL_BUILD_COMMIT`: `git rev-parse --short=12 HEAD`, `-dirty` when
//! `git status --porcelain` lists anything, `unknown` without git), so
//! `parl demo` and `parl experiment` name the code behind their numbers in
//! `report.md` and `results.json` wherever the binary is run from.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace's source: a change here can change the binary, so it must
/// re-stamp (and re-check `-dirty`). Not the whole directory: `target/` and
/// the run outputs would re-run this script on every build.
const WATCHED: [&str; 12] = [
    "Cargo.toml",
    "Cargo.lock",
    "build.rs",
    "src",
    "proto",
    "server",
    "client",
    "sim",
    "dat",
    "tests",
    "migrations",
    "vendor",
];

/// Stdout of `git args` in `dir`, trimmed; `None` when git is missing or
/// fails. `--no-optional-locks`: `git status` must not rewrite the index it
/// is watched by, or every build would re-run this script.
fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("--no-optional-locks")
        .arg("-C")
        .arg(dir)
        .args(args)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

/// `.git/HEAD`, the branch ref it points at (or `packed-refs`, where the
/// ref lives when packed) and the index: what moves on checkout, commit and
/// `git add`.
fn git_files(dir: &Path) -> Vec<PathBuf> {
    let absolute = |p: String| {
        let p = PathBuf::from(p);
        if p.is_absolute() { p } else { dir.join(p) }
    };
    let Some(git_dir) = git(dir, &["rev-parse", "--git-dir"]).map(absolute) else {
        return Vec::new();
    };
    let common = git(dir, &["rev-parse", "--git-common-dir"])
        .map(absolute)
        .unwrap_or_else(|| git_dir.clone());
    let mut files = vec![git_dir.join("HEAD"), git_dir.join("index")];
    if let Some(reference) = git(dir, &["symbolic-ref", "-q", "HEAD"]) {
        files.push(common.join(reference));
    }
    files.push(common.join("packed-refs"));
    files
}

fn main() {
    let dir = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| ".".into()));
    // A path that does not exist would re-run this script on every build.
    for path in git_files(&dir)
        .into_iter()
        .chain(WATCHED.iter().map(|p| dir.join(p)))
        .filter(|p| p.exists())
    {
        println!("cargo:rerun-if-changed={}", path.display());
    }
    let commit = match git(&dir, &["rev-parse", "--short=12", "HEAD"]) {
        Some(head) => match git(&dir, &["status", "--porcelain"]) {
            Some(changes) if !changes.is_empty() => format!("{head}-dirty"),
            _ => head,
        },
        None => "unknown".to_owned(),
    };
    println!("cargo:rustc-env=PARL_BUILD_COMMIT={commit}");
}
