//! Bakes what `rci doctor` and every report say of this binary: the commit it was built from
//! (with `+dirty` when tracked files differed) and the build profile.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    // The sources of every crate the binary links, so an edit anywhere reruns the dirty check.
    for p in [
        "services",
        "proto",
        "Cargo.toml",
        "Cargo.lock",
        ".git/HEAD",
        ".git/index",
    ] {
        println!("cargo:rerun-if-changed={root}/{p}");
    }
    let commit = match git(&["-C", root, "rev-parse", "--short=12", "HEAD"]) {
        Some(hash) if !hash.is_empty() => {
            // --no-optional-locks: `status` must not refresh .git/index, which would rerun
            // this script on every build
            let dirty = git(&[
                "--no-optional-locks",
                "-C",
                root,
                "status",
                "--porcelain",
                "--untracked-files=no",
            ])
            .is_some_and(|s| !s.is_empty());
            if dirty { format!("{hash}+dirty") } else { hash }
        }
        _ => "unknown".to_string(),
    };
    // cargo names the profile family: `debug` for dev and test, `release` for release and bench.
    let profile = match std::env::var("PROFILE").as_deref() {
        Ok("release") => "release",
        _ => "dev",
    };
    println!("cargo:rustc-env=RCI_BUILD_COMMIT={commit}");
    println!("cargo:rustc-env=RCI_BUILD_PROFILE={profile}");
}
