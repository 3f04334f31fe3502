//! `uniworld score`, `uniworld eval` and `uniworld roundtrip` end to end: sub-scores by NAVSIM
//! name, clear errors on bad trajectories, sharded evaluation merging into the same table as
//! one run, tokenizers' round trips beside copying frame t.

use std::process::Command;

fn uniworld() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uniworld"))
}

fn stdout_of(args: &[&str]) -> String {
    let o = uniworld().args(args).output().unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn score_prints_every_subscore_and_rejects_bad_trajectories() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    assert!(uniworld().args(["synth", "--seed", "1003", "--out"]).arg(d).status().unwrap().success());
    let scene = d.join("synth_001003");
    let s = scene.to_str().unwrap();
    let v: serde_json::Value = serde_json::from_str(&stdout_of(&["score", "--scene", s, "--expert", "--json"])).unwrap();
    for k in ["pdms", "nc", "dac", "ttc", "ep", "comfort"] {
        assert!(v[k].as_f64().is_some_and(|x| (0.0..=1.0).contains(&x)), "{k} in {v}");
    }
    assert_eq!((v["nc"].as_f64(), v["dac"].as_f64()), (Some(1.0), Some(1.0)), "the expert is safe and on the road");
    // Told to stand still: the tracker brakes hard from the current speed (less progress, and
    // uncomfortable).
    let still = d.join("still.json");
    std::fs::write(&still, serde_json::json!({ "waypoints": vec![[0.0, 0.0, 0.0]; 8] }).to_string()).unwrap();
    let w: serde_json::Value =
        serde_json::from_str(&stdout_of(&["score", "--scene", s, "--trajectory", still.to_str().unwrap(), "--json"])).unwrap();
    let g = |j: &serde_json::Value, k: &str| j[k].as_f64().unwrap();
    assert!(g(&w, "ep") < g(&v, "ep") && g(&w, "pdms") < g(&v, "pdms") && g(&w, "comfort") == 0.0, "{w} vs expert {v}");
    let text = stdout_of(&["score", "--scene", s, "--expert"]);
    for label in ["PDMS", "NC", "DAC", "EP", "TTC", "C ", "DDC"] {
        assert!(text.contains(label), "{label} missing in\n{text}");
    }
    for (content, expect) in [
        (serde_json::json!({ "waypoints": vec![[1.0, 0.0, 0.0]; 7] }).to_string(), "7 waypoints, expected 8"),
        ("{\"waypoints\": [[1, 0, 0], [1, 0, 0], [1, 0], [1,0,0], [1,0,0], [1,0,0], [1,0,0], [1,0,0]]}".to_string(), "waypoints[2]"),
        ("{\"waypoints\": [[1, 0, null], [1, 0, 0], [1, 0, 0], [1,0,0], [1,0,0], [1,0,0], [1,0,0], [1,0,0]]}".to_string(), "waypoints[0]"),
        ("not json".to_string(), "not JSON"),
    ] {
        let f = d.join("bad.json");
        std::fs::write(&f, content).unwrap();
        let o = uniworld().args(["score", "--scene", s, "--trajectory", f.to_str().unwrap()]).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("bad.json") && err.contains(expect), "{expect}: {err}");
    }
}

#[test]
fn sharded_eval_merges_into_the_unsharded_table() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let p = |n: &str| d.join(n).to_str().unwrap().to_string();
    stdout_of(&["eval", "--seeds", "1000..1002", "--json", &p("all.json"), "--markdown", &p("all.md")]);
    stdout_of(&["eval", "--seeds", "1000..1002", "--shard", "0/2", "--json", &p("s0.json")]);
    stdout_of(&["eval", "--seeds", "1000..1002", "--shard", "1/2", "--json", &p("s1.json")]);
    stdout_of(&["eval", "merge", &p("s0.json"), &p("s1.json"), "--markdown", &p("merged.md")]);
    let all = std::fs::read_to_string(p("all.md")).unwrap();
    let merged = std::fs::read_to_string(p("merged.md")).unwrap();
    // Timing-free and deterministic: the same numbers either way.
    assert_eq!(all, merged);
    for row in ["depth paper", "depth off", "constant velocity", "expert"] {
        assert!(all.contains(row), "row {row} missing:\n{all}");
    }
    // The shipped scheme ablation: a row per scheme, each loaded in its own layout.
    for s in ["A", "B", "C", "D", "E"] {
        assert!(all.contains(&format!("| small-nodepth-{s} depth off |")), "scheme {s} row missing:\n{all}");
    }
    let o = uniworld().args(["eval", "merge", &p("s0.json"), &p("s0.json")]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("appears in two shards"));
    // The table says which precision the tokenizer's convolutions ran in, and shards that ran
    // different ones do not merge; a shard from before the field was recorded ran f32.
    let shard: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p("s1.json")).unwrap()).unwrap();
    assert_eq!(shard["tokenizer_convs"], "f32");
    assert!(all.contains("Tokenizer convolutions: f32."), "{all}");
    let mut other = shard.clone();
    other["tokenizer_convs"] = "bf16 operands on AMX, f32 sums".into();
    std::fs::write(p("s1_bf16.json"), other.to_string()).unwrap();
    let o = uniworld().args(["eval", "merge", &p("s0.json"), &p("s1_bf16.json")]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("ran the tokenizer's convolutions in `bf16 operands on AMX"), "{err}");
    let mut old = shard;
    old.as_object_mut().unwrap().remove("tokenizer_convs");
    std::fs::write(p("s1_old.json"), old.to_string()).unwrap();
    stdout_of(&["eval", "merge", &p("s0.json"), &p("s1_old.json"), "--markdown", &p("merged_old.md")]);
    assert_eq!(all, std::fs::read_to_string(p("merged_old.md")).unwrap());
}

/// `--counterfactual`: rows whose rollout takes one input from the next scene of the whole set
/// (the last scene's from the first), the same in a shard as in one run; the swapped camera
/// history changes the frames, the swapped ego status the plan of the shipped model.
#[test]
fn counterfactual_rows_take_one_input_from_the_next_scene_of_the_set() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/checkpoints/small-nodepth.safetensors");
    let eval = |extra: &[&str], json: &str| {
        stdout_of(
            &[&["eval", "--seeds", "1000..1002", "--checkpoint", model, "--counterfactual", "history,ego", "--json", &p(json)], extra]
                .concat(),
        );
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p(json)).unwrap()).unwrap();
        v["methods"].as_array().unwrap().iter().map(|m| (m["name"].as_str().unwrap().to_string(), m["scenes"].clone())).collect::<Vec<_>>()
    };
    let all = eval(&[], "all.json");
    let rows = |name: &str| all.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("row {name} missing: {all:?}")).1.clone();
    let own = rows("small-nodepth depth off");
    let history = rows("small-nodepth depth off, history from another scene");
    let ego = rows("small-nodepth depth off, ego from another scene");
    for i in 0..2 {
        assert_eq!(history[i]["scene"], own[i]["scene"], "rows are scored against the scene they stand for");
        assert_ne!(history[i]["psnr"], own[i]["psnr"], "the other camera history reaches the frames");
        assert_ne!(ego[i]["l2"], own[i]["l2"], "the other ego status reaches the plan");
    }
    // Shard 1/2 holds the last scene only; its donor is still the set's first.
    let shard = eval(&["--shard", "1/2"], "s1.json");
    for name in ["small-nodepth depth off, history from another scene", "small-nodepth depth off, ego from another scene"] {
        let s = &shard.iter().find(|(n, _)| n == name).unwrap().1;
        assert_eq!(s[0], rows(name)[1], "{name}: shard and one run disagree");
    }
    let o = uniworld().args(["eval", "--seeds", "1000..1001", "--counterfactual", "ego"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--counterfactual") && err.contains("holds 1"), "{err}");
    let o = uniworld().args(["eval", "--counterfactual", "camera"]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("expected history, ego or no-kinematics"));
}

#[test]
fn the_no_kinematics_row_hides_speed_and_acceleration_from_the_model_and_needs_no_other_scene() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("e.json");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/checkpoints/small-nodepth.safetensors");
    stdout_of(&[
        "eval",
        "--seeds",
        "1000..1001",
        "--checkpoint",
        model,
        "--counterfactual",
        "no-kinematics",
        "--json",
        json.to_str().unwrap(),
    ]);
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let row = |name: &str| {
        v["methods"].as_array().unwrap().iter().find(|m| m["name"] == name).unwrap_or_else(|| panic!("row {name} missing: {v}"))["scenes"]
            [0]
        .clone()
    };
    let (own, hidden) = (row("small-nodepth depth off"), row("small-nodepth depth off, ego kinematics hidden"));
    assert_ne!(hidden["l2"], own["l2"], "the hidden kinematics reach the plan");
    assert_eq!(hidden["psnr"].as_array().map(|p| p.len()), own["psnr"].as_array().map(|p| p.len()), "the row has its frames");
    assert_eq!(hidden["scene"], own["scene"]);
}

/// `--tokenizer-convs` on eval and roundtrip as on demo: bf16 runs where the CPU has AMX-BF16
/// and the outputs say so; where it has not, it is refused with the reason before any work and
/// no output is written.
#[test]
fn eval_and_roundtrip_take_the_tokenizer_convs_choice_and_say_which_ran() {
    let dir = tempfile::tempdir().unwrap();
    let has_amx = std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|s| s.contains(" amx_bf16") && s.contains(" amx_tile"));
    let runs: [&[&str]; 2] = [
        &["roundtrip", "--seeds", "1000..1001", "--tokenizer", "patch"],
        &["eval", "--seeds", "1000..1001", "--checkpoint", "random", "--tokenizer", "placeholder"],
    ];
    for args in runs {
        let json = dir.path().join(format!("{}.json", args[0]));
        let o = uniworld().args(args).args(["--tokenizer-convs", "bf16", "--json"]).arg(&json).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        if has_amx {
            assert!(o.status.success(), "{args:?}: {err}");
            let text = std::fs::read_to_string(&json).unwrap();
            assert!(text.contains("\"tokenizer_convs\":") && text.contains("bf16 operands on AMX"), "{text}");
        } else {
            assert!(!o.status.success() && err.contains("--tokenizer-convs bf16") && err.contains("AMX"), "{args:?}: {err}");
            assert!(!json.exists());
        }
    }
    // The default, f32, is named in roundtrip's rows and header.
    let json = dir.path().join("f32.json");
    let o = uniworld().args(runs[0]).arg("--json").arg(&json).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("tokenizer convolutions: f32"));
    let rows: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    assert!(rows.as_array().unwrap().iter().all(|r| r["tokenizer_convs"] == "f32"), "{rows}");
}

#[test]
fn unweighted_frame_decode_reads_the_loss_weights_of_the_stage_that_trained_frames() {
    use uniworld_model::pipeline::load::{frame_decode, FrameDecodeChoice as FrameDecodeArg};
    use uniworld_model::vla::rollout::FrameDecode;
    let dir = tempfile::tempdir().unwrap();
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/small-nodepth.safetensors");
    assert_eq!(frame_decode(FrameDecodeArg::Argmax, Some(&shipped)).unwrap(), FrameDecode::Argmax);
    assert_eq!(frame_decode(FrameDecodeArg::Unweighted, Some(&shipped)).unwrap(), FrameDecode::Unweighted { alpha: 1.0, beta: 0.4 });
    // No card (e.g. a released checkpoint): the training defaults.
    assert_eq!(
        frame_decode(FrameDecodeArg::Unweighted, Some(&dir.path().join("none.safetensors"))).unwrap(),
        FrameDecode::Unweighted { alpha: 1.0, beta: 0.4 }
    );
    // A refit card (0 steps) over a joint stage trained with other weights: the joint stage's.
    let card: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(shipped.with_extension("card.json")).unwrap()).unwrap();
    let mut edited = card.clone();
    edited["config"]["alpha"] = 9.0.into();
    edited["init_card"]["config"]["alpha"] = 2.0.into();
    edited["init_card"]["config"]["beta"] = 0.5.into();
    let ckpt = dir.path().join("m.safetensors");
    std::fs::write(dir.path().join("m.card.json"), edited.to_string()).unwrap();
    assert_eq!(frame_decode(FrameDecodeArg::Unweighted, Some(&ckpt)).unwrap(), FrameDecode::Unweighted { alpha: 2.0, beta: 0.5 });
    // Non-positive weights or a broken card are errors that name the card.
    edited["init_card"]["config"]["beta"] = 0.0.into();
    std::fs::write(dir.path().join("m.card.json"), edited.to_string()).unwrap();
    assert!(frame_decode(FrameDecodeArg::Unweighted, Some(&ckpt)).unwrap_err().to_string().contains("beta 0"));
    std::fs::write(dir.path().join("m.card.json"), "{").unwrap();
    assert!(format!("{:#}", frame_decode(FrameDecodeArg::Unweighted, Some(&ckpt)).unwrap_err()).contains("m.card.json"));
}

#[test]
fn eval_with_i3d_weights_reports_fvd_on_400_features_and_names_a_bad_file() {
    use uniworld_model::metrics::i3d;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Random weights under the port's key names (the real Kinetics weights are not available).
    let mut t = uniworld_model::weights::random_tensors(&i3d::expected_tensors().unwrap(), 5).unwrap();
    for (k, v) in t.iter_mut() {
        if k.ends_with("running_var") {
            *v = v.abs().unwrap();
        }
    }
    let weights = d.join("i3d.safetensors");
    candle_core::safetensors::save(&t, &weights).unwrap();
    let ckpt = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/small-nodepth.safetensors");
    let json = d.join("r.json");
    let table = stdout_of(&[
        "eval",
        "--seeds",
        "1000..1001",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--i3d",
        weights.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(table.contains("FVD (I3D logits") && table.contains("i3d.safetensors"), "{table}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let feats = &r["methods"][0]["scenes"][0]["features"];
    assert_eq!((feats[0].as_array().unwrap().len(), feats[1].as_array().unwrap().len()), (400, 400));
    // Copy-last's generated clip differs from the real one, so its features do too.
    let copy = r["methods"].as_array().unwrap().iter().find(|m| m["name"].as_str().unwrap().starts_with("constant velocity")).unwrap();
    assert_ne!(copy["scenes"][0]["features"][0], copy["scenes"][0]["features"][1]);
    std::fs::write(d.join("bad.safetensors"), b"not weights").unwrap();
    let o = uniworld().args(["eval", "--seeds", "1000..1001", "--i3d", d.join("bad.safetensors").to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("bad.safetensors"), "{err}");
}

#[test]
fn checkpoints_with_one_file_name_get_their_own_rows() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/small-nodepth.safetensors");
    let other = dir.path().join("small-nodepth.safetensors");
    std::fs::copy(&shipped, &other).unwrap();
    let json = dir.path().join("r.json");
    stdout_of(&[
        "eval",
        "--seeds",
        "1000..1001",
        "--checkpoint",
        shipped.to_str().unwrap(),
        "--checkpoint",
        other.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows: Vec<(&str, usize)> =
        r["methods"].as_array().unwrap().iter().map(|m| (m["name"].as_str().unwrap(), m["scenes"].as_array().unwrap().len())).collect();
    let model_rows: Vec<&(&str, usize)> = rows.iter().filter(|(n, _)| n.contains("small-nodepth")).collect();
    assert_eq!(model_rows.len(), 2, "{rows:?}");
    assert!(model_rows.iter().all(|(_, scenes)| *scenes == 1), "{rows:?}");
    let o = uniworld()
        .args(["eval", "--seeds", "1000..1001", "--checkpoint", shipped.to_str().unwrap(), "--checkpoint", shipped.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("given twice"));
}

#[test]
fn parity_checks_the_scorer_against_navsims_fixtures_from_the_cli() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/pdm");
    let o = uniworld().arg("parity").arg(&dir).output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains("4 fixtures passed"), "{out}{}", String::from_utf8_lossy(&o.stderr));
    let o = uniworld().arg("parity").arg(&dir).args(["--only", "comfort"]).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("1 fixtures passed"));
}

#[test]
fn roundtrip_scores_each_tokenizer_on_the_same_frames_beside_copying_frame_t() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let json = dir.path().join(name);
        let args = ["roundtrip", "--seeds", "1000..1003", "--tokenizer", "patch", "--tokenizer", "placeholder", "--json"];
        let o = uniworld().args(args).arg(&json).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(json).unwrap()
    };
    let text = run("a.json");
    assert_eq!(text, run("b.json"), "the same scenes give the same scores");
    let rows: serde_json::Value = serde_json::from_str(&text).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 3, "two tokenizers and the copy baseline");
    let psnr = |r: &serde_json::Value| r["psnr"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>();
    let (patch, copy) = (psnr(&rows[0]), psnr(&rows[2]));
    assert_eq!(patch.len(), 8, "t+0.5 s .. t+4 s");
    assert!(rows[2]["method"].as_str() == Some("copy frame t") && rows[0]["scenes"] == 3);
    // The patch codes carry the change: their round trip beats frame t from 1 s on.
    for h in 1..8 {
        assert!(patch[h] > copy[h] + 1.0, "t+{} s: patch {} dB vs copy {} dB", (h + 1) as f64 / 2.0, patch[h], copy[h]);
    }
    // A tokenizer whose grids do not fit the preset is refused, naming both.
    let o = uniworld().args(["roundtrip", "--seeds", "1000..1001", "--tokenizer", "random:released"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("does not fit model preset `small`"), "{err}");
}
