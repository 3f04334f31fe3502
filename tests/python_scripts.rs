//! The Python side (scripts/): the NAVSIM exporter, the depth script and the cluster example,
//! tested by their own pytest suite (scripts/tests) against this build's binary.

use std::process::Command;

mod support;

#[test]
fn scripts_pytest_suite_passes() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let o = Command::new(support::python())
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .arg(root.join("scripts/tests"))
        .env("UNIWORLD_BIN", env!("CARGO_BIN_EXE_uniworld"))
        .current_dir(root)
        .output()
        .expect("the project's python runs");
    let out = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "scripts/tests failed:\n{out}");
    // Every test file ran: a collection problem must not pass as "no tests".
    assert!(out.contains(" passed"), "{out}");
    assert!(!out.contains(" skipped"), "no test may be skipped:\n{out}");
}
