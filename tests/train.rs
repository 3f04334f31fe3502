//! Training on the tiny preset: the loss drops by a clear margin in a few dozen steps, the
//! checkpoint loads with the strict loader under the upstream key names, and a resumed run
//! continues from the saved optimizer state.

use uniworld_model::pipeline::codec::TokenizerChoice;
use uniworld_model::train::TrainSpec;

fn run(spec: &TrainSpec) -> uniworld_model::error::Result<uniworld_model::train::Card> {
    uniworld_model::train::vla::run(spec, &uniworld_model::progress::Silent)
}
use uniworld_model::train::TrainConfig;
use uniworld_model::vla::Config;
use uniworld_model::world::scene::EgoStatus;

fn spec(out: &std::path::Path, steps: usize, resume: bool) -> TrainSpec {
    TrainSpec {
        train_seeds: (0, 2),
        val_seeds: (1000, 1001),
        resume,
        log_every: 5,
        ..TrainSpec::new(Config::tiny(), TrainConfig { steps, batch: 2, lr: 3e-3, warmup: 5, ..Default::default() }, out.to_path_buf())
    }
}

#[test]
fn tiny_training_lowers_the_loss_saves_a_loadable_checkpoint_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tiny.safetensors");
    let card = run(&spec(&out, 30, false)).unwrap();
    let (first, last) = (card.first_loss.unwrap().loss, card.final_loss.unwrap().loss);
    assert!(last < 0.6 * first, "loss {first} -> {last}");
    assert!(card.curve.windows(2).filter(|w| w[1].loss < w[0].loss).count() >= card.curve.len() / 2, "mostly decreasing: {:?}", card.curve);
    // The strict loader (key names and shapes of the preset) reads it back.
    let model =
        uniworld_model::vla::checkpoint::load_model(&out, &Config::tiny(), candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
    assert!(model.depth_encoder.is_none());
    let resumed = run(&spec(&out, 40, true)).unwrap();
    assert_eq!(resumed.steps_done, 40);
    assert!(resumed.curve.len() > card.curve.len() && resumed.curve[..card.curve.len()] == card.curve[..], "the curve continues");
    assert!(resumed.final_loss.unwrap().loss < last, "training went on from where it stopped");
}

#[test]
fn init_starts_from_a_trained_checkpoint_and_freezing_needs_depth() {
    let dir = tempfile::tempdir().unwrap();
    let first = dir.path().join("a.safetensors");
    let a = run(&spec(&first, 30, false)).unwrap();
    let mut s = spec(&dir.path().join("b.safetensors"), 2, false);
    s.init = Some(first.clone());
    let b = run(&s).unwrap();
    let (fresh, trained, warm) = (a.first_loss.unwrap().loss, a.final_loss.unwrap().loss, b.first_loss.unwrap().loss);
    assert!(warm < 0.5 * (fresh + trained), "initialised run starts near the trained loss: fresh {fresh}, trained {trained}, init {warm}");
    let mut s = spec(&dir.path().join("c.safetensors"), 2, false);
    s.freeze_backbone = true;
    let err = run(&s).expect_err("stage 1 without depth is refused").to_string();
    assert!(err.contains("--depth"), "{err}");
}

#[test]
fn the_same_seed_gives_the_same_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.safetensors"), dir.path().join("b.safetensors"));
    run(&spec(&a, 3, false)).unwrap();
    run(&spec(&b, 3, false)).unwrap();
    assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "two runs from seed 10086 differ");
    let mut other = spec(&dir.path().join("c.safetensors"), 3, false);
    other.train.seed = 7;
    run(&other).unwrap();
    assert!(std::fs::read(&a).unwrap() != std::fs::read(dir.path().join("c.safetensors")).unwrap(), "another seed gives another model");
}

#[test]
fn refitting_the_head_lowers_its_training_error_and_the_card_keeps_every_stage() {
    let dir = tempfile::tempdir().unwrap();
    let trained = dir.path().join("trained.safetensors");
    run(&spec(&trained, 10, false)).unwrap();
    let mut s = spec(&dir.path().join("refit.safetensors"), 0, false);
    s.train_seeds = (0, 4);
    s.init = Some(trained.clone());
    s.refit_head = true;
    let card = run(&s).unwrap();
    let refit = card.head_refit.as_ref().expect("the card records the refit");
    assert_eq!((refit.scenes, refit.rows), (4, 32));
    assert!(refit.l1_after < 0.9 * refit.l1_before, "least squares fits the training waypoints better than 10 Adam steps: {refit:?}");
    assert_eq!(card.init_card.as_ref().map(|c| c.steps_done), Some(10), "the trained stage's card is kept inside");
    // The refit output layer is what the saved checkpoint holds.
    let before = uniworld_model::vla::checkpoint::read_tensors(&trained).unwrap();
    let after = uniworld_model::vla::checkpoint::read_tensors(&dir.path().join("refit.safetensors")).unwrap();
    let w = |m: &std::collections::HashMap<String, candle_core::Tensor>| {
        m["pred_trajectory.weight"].flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    assert_ne!(w(&before), w(&after));
    assert_eq!(
        before["pred_act_mlps.0.weight"].flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        after["pred_act_mlps.0.weight"].flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        "only the output layer moves"
    );
}

#[test]
fn scheme_examples_target_each_query_time_and_label_every_frame_slot() {
    use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec};
    use uniworld_model::vla::scheme::Scheme;
    let scene = uniworld_model::world::generate(0);
    let meta = &scene.meta;
    for scheme in [Scheme::E, Scheme::B, Scheme::D] {
        let cfg = Config::tiny().with_scheme(scheme);
        let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, &cfg, 0, DecodeContext::Causal).unwrap();
        let (ex, seq, _) = uniworld_model::train::build_example(&scene, &cfg, &mut codec, false).unwrap();
        let times: Vec<u32> = cfg.plan().iter().flat_map(|p| p.waypoints.clone()).collect();
        assert_eq!(ex.waypoints.len(), times.len(), "scheme {scheme}: one target per query");
        for (w, &t) in ex.waypoints.iter().zip(&times) {
            let gt = meta.future_trajectory[t as usize - 1];
            assert_eq!(*w, [gt.x as f32, gt.y as f32, gt.heading as f32], "scheme {scheme}: target at t+{t}/10 s");
        }
        if scheme == Scheme::E {
            let navsim: Vec<[f32; 3]> = meta.waypoints.iter().map(|w| [w.x as f32, w.y as f32, w.heading as f32]).collect();
            assert_eq!(ex.waypoints, navsim, "E's targets are the 8 NAVSIM waypoints");
        }
        let labelled = ex.labels.iter().filter(|&&l| l >= 0).count();
        assert_eq!(labelled, cfg.plan().len() * (cfg.layout.dynamic_tokens + 2), "scheme {scheme}: every frame slot is labelled");
        assert_eq!(ex.ids.len(), seq.len());
    }
}

#[test]
fn ego_dropout_of_one_never_trains_the_ego_mlp_on_the_kinematics() {
    let dir = tempfile::tempdir().unwrap();
    let trained = |name: &str, steps: usize, ego_dropout: f64| {
        let out = dir.path().join(name);
        let mut s = spec(&out, steps, false);
        s.train.ego_dropout = ego_dropout;
        let card = run(&s).unwrap();
        assert_eq!(card.config.ego_dropout, ego_dropout, "the card records the recipe");
        uniworld_model::vla::checkpoint::read_tensors(&out).unwrap()["ego_mlps.0.weight"].to_vec2::<f32>().unwrap()
    };
    let (fresh, blind, sighted) =
        (trained("fresh.safetensors", 0, 0.0), trained("blind.safetensors", 6, 1.0), trained("sighted.safetensors", 6, 0.0));
    // Ratio trained / fresh of the ego MLP's input columns, over the rows where the weight is not tiny.
    let ratios = |w: &[Vec<f32>], cols: std::ops::Range<usize>| -> Vec<f32> {
        w.iter().zip(&fresh).flat_map(|(r, f)| cols.clone().filter(|&c| f[c].abs() > 1e-3).map(move |c| r[c] / f[c])).collect()
    };
    let spread = |v: Vec<f32>| v.iter().cloned().fold(f32::MIN, f32::max) - v.iter().cloned().fold(f32::MAX, f32::min);
    // Hidden kinematics get no gradient: those columns only shrink by the common weight decay.
    let kinematics = EgoStatus::KINEMATICS;
    assert!(spread(ratios(&blind, kinematics.clone())) < 1e-5, "the hidden kinematics' weights moved");
    assert!(spread(ratios(&blind, kinematics.end..8)) > 1e-3, "the command's weights still train");
    assert!(spread(ratios(&sighted, kinematics)) > 1e-3, "without dropout the kinematics' weights train");
}
