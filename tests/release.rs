//! The released model's path: the sequence layout with upstream's prompt ids, `--release DIR`
//! resolution, a user's `tokenizer.json` checked against the preset's ids, and (opt-in,
//! `UNIWORLD_REAL_SIZE=1 cargo test --release --test release -- --ignored`) a real-size `.bin`.

use std::path::Path;
use std::process::Command;

mod support;

fn uniworld() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uniworld"))
}

#[test]
fn layout_prints_upstreams_prompt_ids_and_lengths() {
    let o = uniworld().args(["layout", "--preset", "uniworld_vla", "--json"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let seg = |kind: &str| j["segments"].as_array().unwrap().iter().find(|s| s["kind"] == kind).cloned().unwrap();
    let ids = |kind: &str| seg(kind)["ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect::<Vec<_>>();
    assert_eq!(ids("system_prompt"), uniworld_model::vla::prompts::RELEASED_SYSTEM_IDS);
    assert_eq!(ids("user_prompt"), uniworld_model::vla::prompts::RELEASED_USER_IDS);
    assert_eq!((j["prefix_len"].as_u64(), j["total_len"].as_u64()), (Some(1521), Some(1755)));
    for s in j["segments"].as_array().unwrap() {
        assert!(s["name"].is_string() && s["start"].is_u64() && s["len"].is_u64(), "{s}");
    }
    // Another scheme lays out otherwise; the small preset names its placeholder ids.
    let o = uniworld().args(["layout", "--preset", "small", "--scheme", "B", "--json"]).output().unwrap();
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(j["prompts"].as_str().unwrap().starts_with("placeholder") && j["scheme"] == "B", "{j}");
}

#[test]
fn release_dir_names_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let o = uniworld().args(["demo", "--release"]).arg(dir.path()).arg("--out").arg(dir.path().join("x.rrd")).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("ckpt_sft_navsim/unwrapped_model/pytorch_model.bin") && err.contains("is missing"),
        "{err}"
    );
}

/// A word-level tokenizer.json that knows none of the prompt's words.
fn toy_tokenizer(dir: &Path) -> std::path::PathBuf {
    let p = dir.join("tokenizer.json");
    let t = serde_json::json!({
        "version": "1.0", "truncation": null, "padding": null, "added_tokens": [], "normalizer": null,
        "pre_tokenizer": {"type": "Whitespace"}, "post_processor": null, "decoder": null,
        "model": {"type": "WordLevel", "vocab": {"[UNK]": 0, "A": 1}, "unk_token": "[UNK]"}
    });
    std::fs::write(&p, t.to_string()).unwrap();
    p
}

#[test]
fn a_tokenizer_that_disagrees_with_the_presets_ids_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let tok = toy_tokenizer(dir.path());
    let o = uniworld().args(["layout", "--text-tokenizer"]).arg(&tok).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("tokenizer.json") && err.contains("differently") && err.contains("--prompt-ids-from-tokenizer"),
        "{err}"
    );
    // Its ids on request, but they must fill the layout's 28 + 18 positions.
    let o = uniworld().args(["layout", "--prompt-ids-from-tokenizer", "--text-tokenizer"]).arg(&tok).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("holds 28 and 18"), "{err}");
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, "{\"not\": \"a tokenizer\"}").unwrap();
    let o = uniworld().args(["layout", "--text-tokenizer"]).arg(&bad).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a Hugging Face tokenizer.json"));
}

/// Real size (needs ~14 GB of disk and ~10 GB of memory; minutes): a random-weight `.bin` in
/// the release's layout written by scripts/torch_bin.py, inspected from its index, and a demo
/// recorded from it with the released-size tokenizer (random weights).
#[test]
#[ignore = "real size: UNIWORLD_REAL_SIZE=1 cargo test --release --test release -- --ignored"]
fn a_real_size_release_bin_loads_and_records() {
    if std::env::var_os("UNIWORLD_REAL_SIZE").is_none() {
        eprintln!("set UNIWORLD_REAL_SIZE=1 to run");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys.json");
    let o = uniworld().args(["checkpoint", "expected", "--preset", "uniworld_vla", "--json"]).output().unwrap();
    std::fs::write(&keys, &o.stdout).unwrap();
    let ckpt = dir.path().join("ckpt_sft_navsim/unwrapped_model");
    std::fs::create_dir_all(&ckpt).unwrap();
    let bin = ckpt.join("pytorch_model.bin");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/torch_bin.py");
    assert!(Command::new(support::python())
        .arg(script)
        .args(["random"])
        .arg(&keys)
        .arg(&bin)
        .args(["--dtype", "bf16"])
        .status()
        .unwrap()
        .success());
    let o = uniworld().args(["checkpoint", "inspect"]).arg(&bin).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("matches preset `uniworld_vla`"), "{}", String::from_utf8_lossy(&o.stdout));
    let out = dir.path().join("real.rrd");
    let o = uniworld()
        .args(["demo", "--release"])
        .arg(dir.path())
        .args(["--checkpoint"])
        .arg(&bin)
        .args(["--tokenizer", "random:released", "--depth", "off", "--decode-context", "causal", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    if let Ok(v) = Command::new("rerun").args(["rrd", "verify"]).arg(&out).output() {
        assert!(v.status.success());
    }
}

#[test]
fn bench_pipeline_times_every_phase_of_a_rollout_with_peak_rss() {
    let o = uniworld().args(["bench", "--pipeline", "--preset", "small", "--dtype", "f32"]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let secs = |phase: &str| -> f64 {
        let line = text.lines().find(|l| l.trim_start().starts_with(phase)).unwrap_or_else(|| panic!("no {phase} line in\n{text}"));
        line.trim_start()[phase.len()..].split_whitespace().next().unwrap().parse().unwrap()
    };
    let parts: f64 = ["tokenise history", "prefill", "steps", "decode frames"].iter().map(|p| secs(p)).sum();
    assert!(parts > 0.0 && secs("total") >= parts - 1e-6, "{text}");
    assert!(text.contains("8 steps") && text.contains("peak RSS"), "{text}");
    // Where the box has an FMA peak to measure, every phase stands beside its floor; the
    // convolutions cannot beat their FLOPs at the peak, and the total's floor is the phases'.
    if text.contains("floor: conv and backbone FLOPs") {
        let floor = |phase: &str| -> (f64, f64) {
            let line = text.lines().find(|l| l.trim_start().starts_with(phase)).unwrap();
            let rest = line.split("floor").nth(1).unwrap_or_else(|| panic!("no floor on the {phase} line in\n{text}"));
            let mut it = rest.split_whitespace();
            let f: f64 = it.next().unwrap().parse().unwrap();
            let x: f64 = it.nth(1).unwrap().trim_start_matches('x').parse().unwrap();
            (f, x)
        };
        let phases = ["tokenise history", "depth (paper)", "prefill", "steps", "decode frames"];
        let sum: f64 = phases.iter().map(|p| floor(p).0).sum();
        assert!(phases.iter().all(|p| floor(p).0 > 0.0), "{text}");
        assert!((floor("total").0 - sum).abs() <= 0.01 * phases.len() as f64, "{text}");
        assert!(floor("tokenise history").1 >= 1.0 && floor("decode frames").1 >= 1.0, "{text}");
        // The peak probed at the start, before tokenising, then after each part (tokenising,
        // depth, prefill, each step and each step's decode), each probe also the next part's.
        let probes: usize = text.split(" probes,").next().unwrap().rsplit('(').next().unwrap().parse().unwrap();
        assert_eq!(probes, 1 + 1 + 3 + 2 * 8, "{text}");
    }
}

/// `bench --tokenizer`: every op's row on each conv path, each run held to the FMA peak probed
/// just before it (the floor column names the probe), and the probes' spread on the last line.
#[test]
fn bench_tokenizer_holds_each_run_to_the_peak_probed_before_it() {
    let o = uniworld().args(["bench", "--tokenizer", "small", "--reps", "2"]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Vec<&str> = ["encode context", "decode context", "encode dynamic", "decode dynamic"]
        .iter()
        .map(|op| text.lines().find(|l| l.trim_start().starts_with(op)).unwrap_or_else(|| panic!("no {op} row in\n{text}")))
        .collect();
    if text.contains("FMA peak n/a") {
        return;
    }
    for r in &rows {
        // | GFLOP | floor s at PEAK | time s GFLOP/s xX | gemm time s xX | candle time s xX | ...
        let cells: Vec<&str> = r.split('|').map(str::trim).collect();
        let probe: f64 = cells[2].split(" at ").nth(1).unwrap().trim().parse().unwrap();
        let floor: f64 = cells[2].split_whitespace().next().unwrap().parse().unwrap();
        let gflop: f64 = cells[1].parse().unwrap();
        assert!(probe > 0.0 && (floor - gflop / probe).abs() <= 0.006, "the floor is the FLOPs at the run's probe: {r}");
        // time / floor = the probe over the run's GFLOP/s (both printed to a tenth).
        let rate: f64 = cells[3].split_whitespace().nth(2).unwrap().parse().unwrap();
        let x: f64 = cells[3].rsplit('x').next().unwrap().parse().unwrap();
        assert!((x - probe / rate).abs() <= 0.01 * x + 0.01, "the ratio is the run's time over its floor: {r}");
    }
    // 4 ops x 3 conv paths x 2 runs, each after its own probe.
    let spread = text.lines().find(|l| l.contains("FMA peak probed before each of the")).unwrap_or_else(|| panic!("{text}"));
    assert!(spread.contains("each of the 24 runs"), "{spread}");
    let nums: Vec<f64> = spread.split("runs:").nth(1).unwrap().split_whitespace().filter_map(|w| w.parse().ok()).collect();
    assert!(nums.len() == 2 && 0.0 < nums[0] && nums[0] <= nums[1], "{spread}");
    // Each kernel run again at the highest of those probes: its floor no larger, so its ratio
    // no smaller than at its own probe (both to two decimals).
    let best = text.lines().find(|l| l.contains("the kernels held to the highest probe")).unwrap_or_else(|| panic!("{text}"));
    assert!(best.contains(&format!("({:.1} GFLOP/s)", nums[1])), "the highest probe of the spread line: {best}");
    for (op, r) in ["encode context", "decode context", "encode dynamic", "decode dynamic"].iter().zip(&rows) {
        let own: f64 = r.split('|').nth(3).unwrap().trim().rsplit('x').next().unwrap().parse().unwrap();
        // "... encode context 256x448 x3.50, ...": the last word before the comma.
        let cell = best.split(op).nth(1).and_then(|t| t.split(',').next()).and_then(|t| t.split_whitespace().last());
        let at_best: f64 =
            cell.and_then(|w| w.strip_prefix('x')).and_then(|x| x.parse().ok()).unwrap_or_else(|| panic!("no ratio for {op} in {best}"));
        assert!(at_best + 0.011 >= own, "{op}: x{at_best} at the highest probe, x{own} at its own: {best}");
    }
}
