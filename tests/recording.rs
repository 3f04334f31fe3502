//! End to end: the demo writes a valid recording with the documented entity paths, eight steps
//! on the `step` timeline and its provenance; bad input fails cleanly with no partial file.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

mod support;
use support::Watched;

fn uniworld() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uniworld"))
}

/// What one entity holds in a recording.
#[derive(Default, Debug)]
struct Entity {
    /// Values on the `step` timeline.
    steps: BTreeSet<i64>,
    components: BTreeSet<String>,
    /// (width, height) of every encoded image logged there (decoded from the JPEG/PNG bytes).
    image_sizes: BTreeSet<(u32, u32)>,
    /// (dimension names, shape) of every tensor logged there.
    tensor_shapes: BTreeSet<(Vec<String>, Vec<u64>)>,
}

fn read_back(path: &Path) -> BTreeMap<String, Entity> {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut out: BTreeMap<String, Entity> = BTreeMap::new();
    for msg in re_log_encoding::DecoderApp::decode_lazy(file) {
        // The recording's own store; the blueprint store holds view/container entities.
        if let re_log_types::LogMsg::ArrowMsg(store, arrow) = msg.expect("decodable message") {
            if !store.is_recording() {
                continue;
            }
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("chunk");
            let e = out.entry(chunk.entity_path().to_string()).or_default();
            if let Some(col) = chunk.timelines().get(&"step".into()) {
                e.steps.extend(col.times_raw().iter().copied());
            }
            e.components.extend(chunk.component_descriptors().map(|d| d.component.to_string()));
            for blobs in chunk.iter_component::<rerun::components::Blob>("EncodedImage:blob".into()) {
                for b in blobs.iter() {
                    let img = image::load_from_memory(&b.0 .0[..]).expect("logged image decodes");
                    e.image_sizes.insert((img.width(), img.height()));
                }
            }
            for tensors in chunk.iter_component::<rerun::components::TensorData>("Tensor:data".into()) {
                for t in tensors.iter() {
                    let names = t.0.names.iter().flatten().map(|n| n.to_string()).collect();
                    e.tensor_shapes.insert((names, t.0.shape.to_vec()));
                }
            }
        }
    }
    out
}

#[test]
fn demo_recording_reads_back_with_entities_steps_and_properties() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo.rrd");
    let o = uniworld().args(["demo", "--seed", "3", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!dir.path().join("demo.rrd.partial").exists());
    // The size it reports is the finished file's: the stream was closed (footer written)
    // before the rename, not after.
    let said = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    let kib: f64 = said
        .split(" steps, ")
        .nth(1)
        .and_then(|r| r.split(" KiB").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no size in `{said}`"));
    let on_disk = std::fs::metadata(&out).unwrap().len() as f64 / 1024.0;
    assert!((kib - on_disk).abs() < 0.1, "reported {kib} KiB, the file has {on_disk:.1} KiB");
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
        "/attention/mask/legend",
        "/camera/context/image/attention",
        "/camera/dynamic/image/attention",
        "/camera/context/image/frame_pass_attention",
        "/attention/slot_frame",
        "/attention/slot_frame/action_query",
        "/attention/slot_frame/frame_pass",
        "/attention/where/action_query/context_frame",
        "/attention/where/action_query/current_frame",
        "/attention/where/action_query/slot_frame",
        "/attention/where/frame_pass/context_frame",
        "/attention/where/frame_pass/slot_frame",
        "/attention/action_query/heads",
        "/attention/frame_pass/layers",
        "/attention/mask_detail",
        "/attention/mask_detail/labels",
        "/attention/mask_detail/legend",
        "/bev_ego/frame",
        "/bev_ego/legend",
        "/bev_ego/map/drivable_area",
        "/bev_ego/agents/vehicle",
        "/bev_ego/waypoints/ground_truth",
        "/bev_ego/waypoints/predicted",
        "/bev_ego/pdm/simulated_model",
        "/bev_ego/pdm/pdm_closed",
        "/attention/action_query/imagined_frames",
        "/attention/action_query/history_dynamic_frames",
        "/bev/map/drivable_area",
        "/bev/agents/vehicle",
        "/bev/ego",
        "/bev/waypoints/ground_truth",
        "/bev/waypoints/predicted",
        "/metrics/waypoint_l2",
        "/metrics/frame_psnr",
        "/timing/frame_pass_ms",
        "/metrics/pdm/pdms",
        "/timing/phase",
        "/metrics/pdm/nc",
        "/bev/pdm/simulated_model",
        "/bev/pdm/pdm_closed",
        "/log",
    ] {
        assert!(e.contains_key(path), "missing entity {path}; have {:?}", e.keys().collect::<Vec<_>>());
    }
    // The queries' attention: the small preset's 4 layers (x 4 heads) over the keys each saw.
    for (p, dims, lead) in [
        ("/attention/action_query/heads", &["layer", "head", "key"][..], &[4u64, 4][..]),
        ("/attention/frame_pass/layers", &["layer", "key"][..], &[4u64][..]),
    ] {
        assert_eq!(e[p].steps, (1..=8).collect(), "{p}: one tensor per step");
        assert_eq!(e[p].tensor_shapes.len(), 8, "{p}: the keys grow step by step");
        for (names, shape) in &e[p].tensor_shapes {
            assert_eq!(names, dims, "{p}");
            assert!(shape.len() == dims.len() && shape[..lead.len()] == *lead && shape[lead.len()] > 1000, "{p}: {shape:?}");
        }
    }
    assert!(on_disk <= 2048.0, "the demo recording is {on_disk:.0} KiB, over its 2 MiB budget");
    let steps: Vec<i64> = e["/prediction/frame"].steps.iter().copied().collect();
    assert_eq!(steps, (1..=8).collect::<Vec<_>>(), "one predicted frame per step 1..8");
    assert_eq!(e["/bev/waypoints/predicted"].steps.len(), 8);
    assert!(e["/prediction/codes"].steps.contains(&0), "step 0 holds the current frame's codes");
    let sizes = |p: &str| e[p].image_sizes.iter().copied().collect::<Vec<_>>();
    assert_eq!(sizes("/camera/context/image"), [(448, 256)], "contextual history is 256x448");
    assert_eq!(sizes("/camera/dynamic/image"), [(224, 128)], "dynamic history is 128x224");
    assert_eq!(sizes("/prediction/frame"), [(224, 128)]);
    assert_eq!(sizes("/prediction/ground_truth"), [(224, 128)]);
    assert_eq!(sizes("/prediction/codes"), [(7 * 24, 4 * 24)], "4x7 code grid, 24 px cells");
    assert_eq!(sizes("/prediction/frame/uncertainty"), [(7, 4)], "one uncertainty cell per code");
    assert_eq!(e["/prediction/frame/uncertainty"].steps.len(), 8);
    for p in [
        "checkpoint",
        "checkpoint_sha256",
        "config",
        "seed",
        "scheme",
        "depth_mode",
        "uniworld_version",
        "rerun_version",
        "tokenizer",
        "tokenizer_convs",
    ] {
        assert!(e.contains_key(&format!("/__properties/{p}")), "missing property {p}");
    }
    assert!(
        e["/camera/dynamic/depth"].components.iter().any(|c| c.contains("DepthMeter") || c.contains("meter")),
        "depth carries its meter: {:?}",
        e["/camera/dynamic/depth"].components
    );
}

#[test]
fn compare_records_both_branches_under_sibling_roots_with_divergence() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cmp.rrd");
    let o = uniworld().args(["compare", "--seed", "2", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = read_back(&out);
    for root in ["depth_paper", "depth_off"] {
        for p in ["prediction/frame", "bev/waypoints/predicted", "metrics/waypoint_l2", "camera/context/image"] {
            assert!(e.contains_key(&format!("/{root}/{p}")), "missing /{root}/{p}");
        }
        assert!(e.contains_key(&format!("/__properties/{root}.depth_mode")));
        assert_eq!(e[&format!("/{root}/prediction/frame")].steps.len(), 8);
    }
    assert_eq!(e["/compare/waypoint_distance"].steps.iter().copied().collect::<Vec<_>>(), (1..=8).collect::<Vec<_>>());
    assert!(e.contains_key("/compare/codes_differ"));
    let stray: Vec<&String> = e
        .keys()
        .filter(|k| {
            !k.starts_with("/depth_paper/")
                && !k.starts_with("/depth_off/")
                && !k.starts_with("/compare/")
                && !k.starts_with("/__properties")
        })
        .collect();
    assert!(stray.is_empty(), "every entity lives under a branch root or compare/: {stray:?}");
    // Identical branches are refused.
    let o = uniworld().args(["compare", "--b-depth", "auto", "--out"]).arg(dir.path().join("same.rrd")).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("identical"));
}

/// Sends SIGINT to `child` (the same as Ctrl-C in its terminal).
#[cfg(unix)]
fn interrupt(child: &Watched) {
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
}

/// Far above a demo's seconds even on a loaded 2-core box; a hang fails the test instead of CI.
const CHILD_LIMIT: Duration = Duration::from_secs(600);

#[cfg(unix)]
#[test]
fn ctrl_c_mid_rollout_still_leaves_a_valid_recording() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("int.rrd");
    // The MagVIT tokenizer makes pairs slow enough to interrupt one in the middle.
    let mut child = Watched::spawn(
        uniworld().args(["step", "--tokenizer", "random", "--out"]).arg(&out).stdin(Stdio::piped()).stdout(Stdio::piped()),
        CHILD_LIMIT,
    );
    let mut lines = child.stdout_lines();
    let first = lines.next_line().expect("a first line");
    assert!(first.starts_with("step 1/8"), "{first}");
    // Paused at the prompt after pair 1: interrupt, then let it go on to finish the pair.
    interrupt(&child);
    drop(child.stdin().take());
    let rest = lines.rest();
    assert!(child.wait().success());
    let e = read_back(&out);
    let steps = e["/prediction/frame"].steps.len();
    assert!((1..8).contains(&steps), "stopped early with the finished pairs recorded: {steps}; {rest:?}");
    assert!(!dir.path().join("int.rrd.partial").exists());
}

#[cfg(unix)]
#[test]
fn serve_binds_localhost_prints_the_url_and_keeps_serving_until_ctrl_c() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("live.rrd");
    let port = 19000 + (std::process::id() % 1000) as u16;
    let mut child = Watched::spawn(
        uniworld().args(["demo", "--serve", "--port", &port.to_string(), "--out"]).arg(&out).stderr(Stdio::piped()).stdout(Stdio::null()),
        CHILD_LIMIT,
    );
    let mut err = child.stderr_lines();
    err.until("still serving");
    let text = err.seen.join("\n");
    assert!(text.contains(&format!("rerun --connect rerun+http://127.0.0.1:{port}/proxy")), "{text}");
    assert!(out.exists(), "the file is complete while serving");
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_ok(), "server accepts connections on localhost");
    // Still serving after a while: only Ctrl-C ends it.
    std::thread::sleep(Duration::from_millis(300));
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_ok(), "keeps serving until Ctrl-C");
    interrupt(&child);
    assert!(child.wait().success());
}

#[test]
fn same_seed_gives_the_same_rollout() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let out = dir.path().join(name);
        let o = uniworld().args(["step", "--seed", "5", "--out"]).arg(&out).stdin(std::process::Stdio::null()).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        // Keep the model's numbers (waypoints, L2, PSNR, codes), not the timings.
        String::from_utf8(o.stdout)
            .unwrap()
            .lines()
            .filter(|l| l.starts_with("step"))
            .map(|l| l.split("frame ").next().unwrap().to_string())
            .collect::<Vec<_>>()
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
    let leftovers: Vec<_> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.to_string_lossy().ends_with(".partial")).collect())
        .unwrap_or_default();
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
    // Unwritable even for root.
    #[cfg(target_os = "linux")]
    fails_without_partial(&["demo", "--out", "/proc/uniworld-test.rrd"], d, "not writable");
}

#[test]
fn compare_steps_two_schemes_side_by_side_aligned_in_time() {
    // A scheme-B checkpoint (tiny preset, one training step) beside scheme-E random weights.
    let dir = tempfile::tempdir().unwrap();
    let b = dir.path().join("tenhz.safetensors");
    let o = uniworld()
        .args([
            "train",
            "--preset",
            "tiny",
            "--scheme",
            "B",
            "--steps",
            "1",
            "--warmup",
            "1",
            "--train-seeds",
            "0..2",
            "--val-seeds",
            "1000..1001",
            "--out",
        ])
        .arg(&b)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let card: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(b.with_extension("card.json")).unwrap()).unwrap();
    assert_eq!(card["scheme"], "b", "the card names the scheme");
    let o = uniworld().args(["checkpoint", "inspect"]).arg(&b).output().unwrap();
    let listing = String::from_utf8_lossy(&o.stdout);
    assert!(listing.contains("laid out in scheme B") && listing.contains("matches preset `tiny`"), "{listing}");
    let out = dir.path().join("schemes.rrd");
    let o = uniworld()
        .args(["compare", "--preset", "tiny", "--checkpoint", "random", "--b-checkpoint"])
        .arg(&b)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = read_back(&out);
    let steps = |p: &str| e.get(p).map(|x| x.steps.iter().copied().collect::<Vec<_>>()).unwrap_or_default();
    assert_eq!(steps("/ckpt_random/prediction/frame"), (1..=8).collect::<Vec<_>>(), "scheme E: 8 steps at 2 Hz");
    assert_eq!(steps("/ckpt_tenhz/prediction/frame"), (1..=40).collect::<Vec<_>>(), "scheme B: 40 steps at 10 Hz");
    assert_eq!(steps("/compare/waypoint_distance"), (1..=8).collect::<Vec<_>>(), "divergence where both predict the same time");
    assert!(e.contains_key("/ckpt_tenhz/metrics/pdm/pdms"), "B's 2 Hz waypoints are scored");
    for (root, letter) in [("ckpt_random", "E"), ("ckpt_tenhz", "B")] {
        assert!(e.contains_key(&format!("/__properties/{root}.scheme")), "{root} says its scheme ({letter})");
    }
}

/// Strips per logged row of a LineStrips2D entity, in the order the rows were read.
fn strips_per_row(path: &Path, entity: &str) -> Vec<usize> {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut out = Vec::new();
    for msg in re_log_encoding::DecoderApp::decode_lazy(file) {
        if let re_log_types::LogMsg::ArrowMsg(store, arrow) = msg.expect("decodable message") {
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("chunk");
            if !store.is_recording() || chunk.entity_path().to_string() != entity {
                continue;
            }
            for row in chunk.iter_component::<rerun::components::LineStrip2D>("LineStrips2D:strips".into()) {
                out.push(row.iter().count());
            }
        }
    }
    out
}

#[test]
fn v2_agent_kinds_reach_the_bev_and_unobserved_states_are_not_drawn() {
    let dir = tempfile::tempdir().unwrap();
    let o = uniworld().args(["synth", "--seed", "3", "--out"]).arg(dir.path()).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let scene = std::fs::read_dir(dir.path()).unwrap().next().unwrap().unwrap().path();
    let json = scene.join("scene.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(v["agents"].as_array().unwrap().len() >= 2, "seed 3 has at least two agents");
    v["format_version"] = 2.into();
    v["agents"][0]["kind"] = "pedestrian".into();
    // The pedestrian is observed from t-0.9 on only.
    for s in v["agents"][0]["states"].as_array_mut().unwrap().iter_mut().take(10) {
        s["valid"] = false.into();
    }
    v["agents"][1]["kind"] = "traffic_cone".into();
    std::fs::write(&json, serde_json::to_string(&v).unwrap()).unwrap();

    let out = dir.path().join("v2.rrd");
    let o = uniworld().args(["record", "--scene"]).arg(&scene).arg("--out").arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = read_back(&out);
    for p in ["/bev/agents/pedestrian", "/bev/agents/traffic_cone", "/__properties/scene_format_version", "/__properties/pdm_reference"] {
        assert!(e.contains_key(p), "missing {p}; have {:?}", e.keys().collect::<Vec<_>>());
    }
    assert!(e["/bev/agents/pedestrian"].components.iter().any(|c| c.contains("labels")), "non-vehicles carry their kind as a label");
    let rows = strips_per_row(&out, "/bev/agents/pedestrian");
    assert_eq!(rows.len(), 60, "one row per frame time");
    assert_eq!(rows.iter().filter(|&&n| n == 0).count(), 10, "the 10 unobserved states draw nothing: {rows:?}");
    assert_eq!(rows.iter().filter(|&&n| n == 1).count(), 50);
}

/// Every position logged under `prefix` (LineStrips2D strips and Points2D positions).
fn positions_under(path: &Path, prefix: &str) -> Vec<[f32; 2]> {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut out = Vec::new();
    for msg in re_log_encoding::DecoderApp::decode_lazy(file) {
        if let re_log_types::LogMsg::ArrowMsg(store, arrow) = msg.expect("decodable message") {
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("chunk");
            if !store.is_recording() || !chunk.entity_path().to_string().starts_with(prefix) {
                continue;
            }
            for row in chunk.iter_component::<rerun::components::LineStrip2D>("LineStrips2D:strips".into()) {
                out.extend(row.iter().flat_map(|s| s.0.iter().map(|p| [p.x(), p.y()])));
            }
            for row in chunk.iter_component::<rerun::components::Position2D>("Points2D:positions".into()) {
                out.extend(row.iter().map(|p| [p.x(), p.y()]));
            }
        }
    }
    out
}

#[test]
fn the_ego_centred_bev_stays_inside_its_64_m_square() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo.rrd");
    let o = uniworld().args(["demo", "--seed", "5", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Everything is clipped to the square, so the viewer's default fit is the square.
    let pts = positions_under(&out, "/bev_ego");
    assert!(pts.len() > 1000, "{} positions", pts.len());
    let max = pts.iter().map(|p| p[0].abs().max(p[1].abs())).fold(0.0f32, f32::max);
    assert!(max <= 32.0 + 1e-3, "a position {max} m from the ego");
    // Waypoints: the ground truth is drawn ahead of (above) the ego at t.
    let gt = positions_under(&out, "/bev_ego/waypoints/ground_truth");
    assert!(gt.iter().any(|p| p[1] < -5.0), "ground-truth waypoints ahead of the ego: {gt:?}");
}

#[test]
fn properties_name_files_without_the_machines_absolute_paths() {
    let dir = tempfile::tempdir().unwrap();
    let o = uniworld().args(["synth", "--seed", "2", "--out"]).arg(dir.path()).output().unwrap();
    assert!(o.status.success());
    let scene = std::fs::read_dir(dir.path()).unwrap().next().unwrap().unwrap().path();
    let out = dir.path().join("r.rrd");
    let o = uniworld().args(["record", "--scene"]).arg(&scene).arg("--out").arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let file = std::io::BufReader::new(std::fs::File::open(&out).unwrap());
    let mut props = BTreeMap::new();
    for msg in re_log_encoding::DecoderApp::decode_lazy(file) {
        if let re_log_types::LogMsg::ArrowMsg(store, arrow) = msg.expect("decodable message") {
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("chunk");
            let entity = chunk.entity_path().to_string();
            if !store.is_recording() || !entity.starts_with("/__properties/") {
                continue;
            }
            for row in chunk.iter_component::<rerun::components::Text>("TextDocument:text".into()) {
                for t in row.iter() {
                    props.insert(entity.clone(), t.as_str().to_string());
                }
            }
        }
    }
    assert_eq!(props["/__properties/checkpoint"], "checkpoints/small-depth.safetensors", "shipped: relative to the project");
    assert_eq!(props["/__properties/scene"], scene.file_name().unwrap().to_string_lossy(), "a user's file: its name");
    let here = std::fs::canonicalize(env!("CARGO_MANIFEST_DIR")).unwrap();
    for (k, v) in &props {
        assert!(!v.contains(here.to_str().unwrap()) && !v.contains(dir.path().to_str().unwrap()), "{k} names an absolute path: {v}");
    }
}

#[test]
fn compare_b_frames_ground_truth_and_blank_name_their_frame_source() {
    for (flag, root) in [("ground-truth", "frames_ground_truth"), ("blank", "frames_blank")] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("b.rrd");
        let o = uniworld().args(["compare", "--b-frames", flag, "--out"]).arg(&out).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let e = read_back(&out);
        for p in [
            "/frames_imagined/bev_ego/waypoints/predicted".to_string(),
            format!("/{root}/bev_ego/waypoints/predicted"),
            format!("/__properties/{root}.frame_source"),
            "/compare/waypoint_distance".to_string(),
        ] {
            assert!(e.contains_key(&p), "missing {p}; have {:?}", e.keys().filter(|k| k.contains("propert")).collect::<Vec<_>>());
        }
    }
}
