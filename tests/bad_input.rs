//! A hostile but realistic user's inputs, each built in a temp dir and run under a watchdog:
//! every case must end (no hang), without a panic, with a non-zero exit and a message that
//! names the file, field or flag, and leave no `.partial` output behind.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

mod support;
use support::Watched;

fn uniworld() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uniworld"))
}

/// Far above any case's seconds on a loaded 2-core box; a hang fails the test.
const LIMIT: Duration = Duration::from_secs(300);

struct Outcome {
    code: Option<i32>,
    stderr: String,
}

fn run_watched(cmd: &mut Command) -> Outcome {
    let mut child = Watched::spawn(cmd.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::piped()), LIMIT);
    let mut err = child.stderr_lines();
    let lines = err.rest();
    let status = child.wait();
    Outcome { code: status.code(), stderr: lines.join("\n") }
}

fn partials(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() && !p.is_symlink() {
                stack.push(p);
            } else if p.to_string_lossy().ends_with(".partial") {
                out.push(p);
            }
        }
    }
    out
}

/// One scene folder written by `synth`, shared by the scene cases (copied per case).
fn synthetic_scene(root: &Path) -> PathBuf {
    let o = uniworld().args(["synth", "--seed", "3", "--count", "1", "--out"]).arg(root).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::read_dir(root).unwrap().flatten().map(|e| e.path()).find(|p| p.join("scene.json").exists()).unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to.join("frames")).unwrap();
    std::fs::copy(from.join("scene.json"), to.join("scene.json")).unwrap();
    for e in std::fs::read_dir(from.join("frames")).unwrap().flatten() {
        std::fs::copy(e.path(), to.join("frames").join(e.file_name())).unwrap();
    }
}

/// A copy of `scene` whose scene.json is changed by `edit`.
fn edited_scene(scene: &Path, dir: &Path, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let to = dir.join("scene");
    copy_dir(scene, &to);
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(to.join("scene.json")).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(to.join("scene.json"), serde_json::to_string(&v).unwrap()).unwrap();
    to
}

fn trajectory(dir: &Path, json: &str) -> String {
    let p = dir.join("traj.json");
    std::fs::write(&p, json).unwrap();
    p.display().to_string()
}

/// A case: what it sets up in its own temp dir (given the shared scene), the arguments, and
/// what stderr must name.
/// Builds a case's files in its temp dir (second argument), given the shared scene, and
/// returns its arguments.
type Setup = Box<dyn Fn(&Path, &Path) -> Vec<String>>;

struct Case {
    name: &'static str,
    args: Setup,
    says: &'static [&'static str],
}

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

fn cases() -> Vec<Case> {
    let score = |scene: &Path, traj: String| s(&["score", "--scene", scene.to_str().unwrap(), "--trajectory", &traj]);
    vec![
        Case {
            name: "huge waypoints (the scorer's fit used to loop forever)",
            args: Box::new(move |sc, d| {
                let w: Vec<String> = (1..=8).map(|i| format!("[{:e}, 0, 0]", 1e160 * i as f64)).collect();
                score(sc, trajectory(d, &format!("{{\"waypoints\": [{}]}}", w.join(","))))
            }),
            says: &["traj.json", "waypoints[0]", "magnitude"],
        },
        Case {
            name: "null inside a waypoint",
            args: Box::new(move |sc, d| score(sc, trajectory(d, "[[1,0,0],[2,null,0],[3,0,0],[4,0,0],[5,0,0],[6,0,0],[7,0,0],[8,0,0]]"))),
            says: &["waypoints[1]", "3 finite numbers"],
        },
        Case {
            name: "a string inside a waypoint",
            args: Box::new(move |sc, d| score(sc, trajectory(d, "[[1,0,0],[2,0,\"x\"],[3,0,0],[4,0,0],[5,0,0],[6,0,0],[7,0,0],[8,0,0]]"))),
            says: &["waypoints[1]"],
        },
        Case {
            name: "seven waypoints",
            args: Box::new(move |sc, d| score(sc, trajectory(d, "[[1,0,0],[2,0,0],[3,0,0],[4,0,0],[5,0,0],[6,0,0],[7,0,0]]"))),
            says: &["7 waypoints", "expected 8"],
        },
        Case {
            name: "trajectory is /dev/zero",
            args: Box::new(move |sc, d| {
                let p = d.join("zero.json");
                std::os::unix::fs::symlink("/dev/zero", &p).unwrap();
                score(sc, p.display().to_string())
            }),
            says: &["zero.json", "a device"],
        },
        Case {
            name: "scene.json is /dev/zero",
            args: Box::new(|sc, d| {
                let to = d.join("scene");
                copy_dir(sc, &to);
                std::fs::remove_file(to.join("scene.json")).unwrap();
                std::os::unix::fs::symlink("/dev/zero", to.join("scene.json")).unwrap();
                s(&["score", "--scene", to.to_str().unwrap(), "--expert"])
            }),
            says: &["scene.json", "a device"],
        },
        Case {
            name: "a scene value of 1e308",
            args: Box::new(|sc, d| {
                let to = edited_scene(sc, d, |v| v["ego_states"][19]["x"] = serde_json::json!(1e308));
                s(&["score", "--scene", to.to_str().unwrap(), "--expert"])
            }),
            says: &["scene.json", "ego_states[19]", "magnitude"],
        },
        Case {
            name: "empty route centerline (used to panic in geometry)",
            args: Box::new(|sc, d| {
                let to = edited_scene(sc, d, |v| v["map"]["route_centerline"] = serde_json::json!([]));
                s(&["record", "--scene", to.to_str().unwrap(), "--out", d.join("x.rrd").to_str().unwrap()])
            }),
            says: &["scene.json", "map.route_centerline", "at least 2"],
        },
        Case {
            name: "current frame 0",
            args: Box::new(|sc, d| {
                let to = edited_scene(sc, d, |v| v["current_frame"] = serde_json::json!(0));
                s(&["score", "--scene", to.to_str().unwrap(), "--expert"])
            }),
            says: &["current_frame", "expected 19"],
        },
        Case {
            name: "frame rate 0",
            args: Box::new(|sc, d| {
                let to = edited_scene(sc, d, |v| v["frame_rate_hz"] = serde_json::json!(0.0));
                s(&["score", "--scene", to.to_str().unwrap(), "--expert"])
            }),
            says: &["frame_rate_hz", "expected 10"],
        },
        Case {
            name: "negative agent length",
            args: Box::new(|sc, d| {
                let to = edited_scene(sc, d, |v| {
                    if v["agents"].as_array().is_some_and(|a| !a.is_empty()) {
                        v["agents"][0]["length"] = serde_json::json!(-4.0);
                    } else {
                        v["current_frame"] = serde_json::json!(-4); // no agents: fail on a field anyway
                    }
                });
                s(&["score", "--scene", to.to_str().unwrap(), "--expert"])
            }),
            says: &["scene.json"],
        },
        Case {
            name: "camera 640x480",
            args: Box::new(|sc, d| {
                let to = edited_scene(sc, d, |v| {
                    v["camera"]["width"] = serde_json::json!(640);
                    v["camera"]["height"] = serde_json::json!(480);
                });
                s(&["record", "--scene", to.to_str().unwrap(), "--out", d.join("x.rrd").to_str().unwrap()])
            }),
            says: &["scene.json", "camera", "640x480", "448x256"],
        },
        Case {
            name: "--connect to a port nobody listens on (used to block forever)",
            args: Box::new(|_, d| s(&["demo", "--connect", "127.0.0.1:1", "--out", d.join("x.rrd").to_str().unwrap()])),
            says: &["--connect", "127.0.0.1:1"],
        },
        Case {
            name: "--serve on an address of another machine",
            args: Box::new(|_, d| s(&["demo", "--serve", "--bind", "192.0.2.1", "--out", d.join("x.rrd").to_str().unwrap()])),
            says: &["--serve", "cannot bind"],
        },
        Case {
            name: "--serve on a port in use",
            args: Box::new(|_, d| {
                // Held for the rest of the test process, so the port stays taken.
                let taken = Box::leak(Box::new(std::net::TcpListener::bind("127.0.0.1:0").unwrap()));
                let port = taken.local_addr().unwrap().port().to_string();
                s(&["demo", "--serve", "--port", &port, "--out", d.join("x.rrd").to_str().unwrap()])
            }),
            says: &["--serve", "cannot bind"],
        },
        Case {
            name: "train --out names a directory",
            args: Box::new(|_, d| {
                std::fs::create_dir(d.join("m.safetensors")).unwrap();
                s(&["train", "--preset", "tiny", "--out", d.join("m.safetensors").to_str().unwrap()])
            }),
            says: &["m.safetensors", "is a directory"],
        },
        Case {
            name: "--out names a directory",
            args: Box::new(|_, d| {
                std::fs::create_dir(d.join("taken.rrd")).unwrap();
                s(&["demo", "--force", "--out", d.join("taken.rrd").to_str().unwrap()])
            }),
            says: &["taken.rrd", "is a directory"],
        },
        Case {
            name: "eval --json names a directory",
            args: Box::new(|_, d| s(&["eval", "--seeds", "1000..1001", "--json", d.to_str().unwrap()])),
            says: &["--json", "is a directory"],
        },
        Case { name: "eval --seeds 10..5", args: Box::new(|_, _| s(&["eval", "--seeds", "10..5"])), says: &["--seeds", "empty range"] },
        Case { name: "eval --seeds 5..5", args: Box::new(|_, _| s(&["eval", "--seeds", "5..5"])), says: &["--seeds", "empty range"] },
        Case { name: "eval merge without files", args: Box::new(|_, _| s(&["eval", "merge"])), says: &["no shard files"] },
        Case {
            name: "synth past the last seed",
            args: Box::new(|_, d| s(&["synth", "--seed", &u64::MAX.to_string(), "--count", "2", "--out", d.to_str().unwrap()])),
            says: &["--seed", "--count"],
        },
        Case {
            name: "train --batch 0",
            args: Box::new(|_, d| s(&["train", "--batch", "0", "--out", d.join("m.safetensors").to_str().unwrap()])),
            says: &["--batch 0"],
        },
        Case {
            name: "train --ego-dropout 1.5",
            args: Box::new(|_, d| s(&["train", "--ego-dropout", "1.5", "--out", d.join("m.safetensors").to_str().unwrap()])),
            says: &["--ego-dropout 1.5", "[0e0, 1e0]"],
        },
        Case {
            name: "train --lr NaN",
            args: Box::new(|_, d| s(&["train", "--lr", "NaN", "--out", d.join("m.safetensors").to_str().unwrap()])),
            says: &["--lr NaN", "finite"],
        },
        Case {
            name: "train --entropy-weight inf",
            args: Box::new(|_, d| {
                s(&["train", "--tokenizer-stage", "small", "--entropy-weight", "inf", "--out", d.join("t.safetensors").to_str().unwrap()])
            }),
            says: &["--entropy-weight inf", "finite"],
        },
        Case {
            name: "a checkpoint with NaN weights",
            args: Box::new(|_, d| {
                let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/small-nodepth.safetensors");
                let mut bytes = std::fs::read(src).unwrap();
                // Past the header, every 4-byte word set to a NaN: all tensors poisoned.
                let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize + 8;
                for w in bytes[header..].chunks_exact_mut(4) {
                    w.copy_from_slice(&f32::NAN.to_le_bytes());
                }
                let p = d.join("nan.safetensors");
                std::fs::write(&p, bytes).unwrap();
                s(&["demo", "--depth", "off", "--checkpoint", p.to_str().unwrap(), "--out", d.join("x.rrd").to_str().unwrap()])
            }),
            says: &["nan.safetensors", "NaN or infinite"],
        },
        Case {
            name: "a checkpoint given as a pipe",
            args: Box::new(|_, d| {
                let p = d.join("fifo.safetensors");
                assert!(Command::new("mkfifo").arg(&p).status().unwrap().success());
                s(&["checkpoint", "inspect", p.to_str().unwrap()])
            }),
            says: &["fifo.safetensors", "a pipe"],
        },
    ]
}

#[cfg(unix)]
#[test]
fn every_bad_input_gets_a_clear_error_and_leaves_nothing_behind() {
    let shared = tempfile::tempdir().unwrap();
    let scene = synthetic_scene(shared.path());
    let mut failures = Vec::new();
    let all = cases();
    for case in &all {
        let dir = tempfile::tempdir().unwrap();
        let args = (case.args)(&scene, dir.path());
        let out = run_watched(uniworld().args(&args).current_dir(dir.path()));
        let mut wrong = Vec::new();
        if out.code == Some(0) || out.code.is_none() {
            wrong.push(format!("exit {:?}", out.code));
        }
        if out.stderr.contains("panicked") || out.code == Some(101) {
            wrong.push("panicked".into());
        }
        wrong.extend(case.says.iter().filter(|w| !out.stderr.contains(*w)).map(|w| format!("no `{w}` in the message")));
        let left = partials(dir.path());
        if !left.is_empty() {
            wrong.push(format!("left {left:?}"));
        }
        if !wrong.is_empty() {
            failures.push(format!("{}: {}\n  args {args:?}\n  stderr: {}", case.name, wrong.join("; "), out.stderr));
        }
    }
    eprintln!("{} bad inputs, {} clear errors", all.len(), all.len() - failures.len());
    assert!(failures.is_empty(), "{} of {} cases:\n{}", failures.len(), all.len(), failures.join("\n"));
}

#[cfg(unix)]
#[test]
fn sigterm_mid_rollout_leaves_a_valid_recording_as_ctrl_c_does() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("term.rrd");
    let mut child = Watched::spawn(
        uniworld()
            .args(["step", "--tokenizer", "random", "--out"])
            .arg(&out)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null()),
        LIMIT,
    );
    let mut lines = child.stdout_lines();
    lines.until("step 1/8");
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    drop(child.stdin().take()); // stdin closed: the step prompt runs on until the stop
    let status = child.wait();
    assert!(status.success(), "SIGTERM ends the run cleanly: {status:?}");
    assert!(out.exists() && partials(dir.path()).is_empty(), "the recording is whole and renamed");
    let o = Command::new("rerun").args(["rrd", "verify"]).arg(&out).output();
    if let Ok(o) = o {
        assert!(o.status.success(), "rerun rrd verify: {}", String::from_utf8_lossy(&o.stderr));
    }
}

#[cfg(target_os = "linux")]
#[test]
fn a_full_stdout_is_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let scene = synthetic_scene(dir.path());
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    let o = uniworld().args(["score", "--expert", "--scene"]).arg(&scene).stdout(full).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && !err.contains("panicked") && err.contains("standard output"), "{:?}: {err}", o.status);
}

#[cfg(unix)]
#[test]
fn serve_on_port_zero_prints_the_port_it_got() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p0.rrd");
    let mut child = Watched::spawn(
        uniworld()
            .args(["demo", "--preset", "tiny", "--serve", "--port", "0", "--out"])
            .arg(&out)
            .stdout(Stdio::null())
            .stderr(Stdio::piped()),
        LIMIT,
    );
    let mut err = child.stderr_lines();
    let line = err.until("rerun --connect");
    let port: u16 = line.split("127.0.0.1:").nth(1).and_then(|r| r.split(['/', '`', ' ']).next()).and_then(|p| p.parse().ok()).unwrap_or(0);
    assert_ne!(port, 0, "the real port is printed: {line}");
    err.until("still serving");
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
    assert!(child.wait().success());
}
