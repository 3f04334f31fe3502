//! End to end: the demo writes a valid recording with the documented entity paths, eight steps
//! on the `step` timeline and its provenance; bad input fails cleanly with no partial file.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

fn uniworld() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uniworld"))
}

/// entity path -> (values on the `step` timeline, component names)
fn read_back(path: &Path) -> BTreeMap<String, (BTreeSet<i64>, BTreeSet<String>)> {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut out: BTreeMap<String, (BTreeSet<i64>, BTreeSet<String>)> = BTreeMap::new();
    for msg in re_log_encoding::DecoderApp::decode_lazy(file) {
        if let re_log_types::LogMsg::ArrowMsg(_, arrow) = msg.expect("decodable message") {
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("chunk");
            let e = out.entry(chunk.entity_path().to_string()).or_default();
            if let Some(col) = chunk.timelines().get(&"step".into()) {
                e.0.extend(col.times_raw().iter().copied());
            }
            e.1.extend(chunk.component_descriptors().map(|d| d.component.to_string()));
        }
    }
    out
}

#[test]
fn demo_recording_reads_back_with_entities_steps_and_properties() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo.rrd");
    let st = uniworld().args(["demo", "--seed", "3", "--out"]).arg(&out).status().unwrap();
    assert!(st.success());
    assert!(!dir.path().join("demo.rrd.partial").exists());
    let e = read_back(&out);
    for path in [
        "/camera/context/image",
        "/camera/dynamic/image",
        "/camera/dynamic/depth",
        "/camera/context/image/waypoints/ground_truth",
        "/camera/context/image/waypoints/predicted",
        "/prediction/frame",
        "/prediction/ground_truth",
        "/prediction/codes",
        "/attention/mask",
        "/attention/mask/segments",
        "/attention/action_query/imagined_frames",
        "/attention/action_query/history_dynamic_frames",
        "/bev/map/drivable_area",
        "/bev/agents",
        "/bev/ego",
        "/bev/waypoints/ground_truth",
        "/bev/waypoints/predicted",
        "/metrics/waypoint_l2",
        "/metrics/frame_psnr",
        "/timing/frame_pass_ms",
        "/log",
    ] {
        assert!(e.contains_key(path), "missing entity {path}; have {:?}", e.keys().collect::<Vec<_>>());
    }
    let steps: Vec<i64> = e["/prediction/frame"].0.iter().copied().collect();
    assert_eq!(steps, (1..=8).collect::<Vec<_>>(), "one predicted frame per step 1..8");
    assert_eq!(e["/bev/waypoints/predicted"].0.len(), 8);
    assert!(e["/prediction/codes"].0.contains(&0), "step 0 holds the current frame's codes");
    for p in ["checkpoint", "checkpoint_sha256", "config", "seed", "scheme", "depth_mode", "uniworld_version", "rerun_version", "tokenizer"] {
        assert!(e.contains_key(&format!("/__properties/{p}")), "missing property {p}");
    }
    assert!(e["/camera/dynamic/depth"].1.iter().any(|c| c.contains("DepthMeter") || c.contains("meter")), "depth carries its meter: {:?}", e["/camera/dynamic/depth"].1);
}

#[test]
fn same_seed_gives_the_same_rollout() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let out = dir.path().join(name);
        let o = uniworld().args(["step", "--seed", "5", "--out"]).arg(&out).stdin(std::process::Stdio::null()).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        // Keep the model's numbers (waypoints, L2, PSNR, codes), not the timings.
        String::from_utf8(o.stdout).unwrap().lines().filter(|l| l.starts_with("pair")).map(|l| l.split("frame ").next().unwrap().to_string()).collect::<Vec<_>>()
    };
    let (a, b) = (run("a.rrd"), run("b.rrd"));
    assert_eq!(a.len(), 8, "stdin closed: runs to the end");
    assert_eq!(a, b);
}

fn fails_without_partial(args: &[&str], dir: &Path, expect_in_stderr: &str) {
    let o = uniworld().args(args).output().unwrap();
    assert!(!o.status.success(), "{args:?} should fail");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(expect_in_stderr), "{args:?}: stderr `{err}` lacks `{expect_in_stderr}`");
    let leftovers: Vec<_> = std::fs::read_dir(dir).map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.to_string_lossy().ends_with(".partial")).collect()).unwrap_or_default();
    assert!(leftovers.is_empty(), "partial files left: {leftovers:?}");
}

#[test]
fn bad_input_gives_clear_errors_and_leaves_no_partial_recording() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = d.join("x.rrd");
    let outs = out.to_str().unwrap();
    fails_without_partial(&["record", "--scene", d.join("nope").to_str().unwrap(), "--out", outs], d, "nope");
    let bad_ckpt = d.join("bad.safetensors");
    std::fs::write(&bad_ckpt, b"this is not a checkpoint at all").unwrap();
    fails_without_partial(&["demo", "--checkpoint", bad_ckpt.to_str().unwrap(), "--out", outs], d, "bad.safetensors");
    fails_without_partial(&["demo", "--out", d.join("missing/dir/x.rrd").to_str().unwrap()], d, "does not exist");
    std::fs::write(&out, b"old").unwrap();
    fails_without_partial(&["demo", "--out", outs], d, "--force");
    assert_eq!(std::fs::read(&out).unwrap(), b"old", "existing file untouched");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let ro = d.join("ro");
        std::fs::create_dir(&ro).unwrap();
        std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).unwrap();
        // root can write anywhere; only check where permissions bite.
        if std::fs::write(ro.join("probe"), b"").is_err() {
            fails_without_partial(&["demo", "--out", ro.join("x.rrd").to_str().unwrap()], &ro, "not writable");
        }
    }
}
