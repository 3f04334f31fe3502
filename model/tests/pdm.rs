//! The PDM score pieces against the real NAVSIM v1.1 code's outputs (../shared/fixtures/pdm).

use std::path::PathBuf;

#[test]
fn every_pdm_fixture_of_navsim_is_matched() {
    // The comparisons live in the library (`uniworld parity DIR` runs the same ones).
    let dir = std::env::var_os("UNIWORLD_PDM_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/pdm"));
    let reports = uniworld_model::parity::run_dir(&dir, None).unwrap();
    let kinds: Vec<&str> = reports.iter().map(|r| r.kind.as_str()).collect();
    assert_eq!(kinds, ["aggregate", "comfort", "scorer", "simulation"], "every PDM fixture file read");
    for r in &reports {
        assert!(r.checks.len() > 5, "{}: {} checks", r.kind, r.checks.len());
        let failed: Vec<_> = r.checks.iter().filter(|c| !c.passed).collect();
        assert!(failed.is_empty(), "{}: {failed:#?}", r.kind);
    }
}

#[test]
fn synthetic_expert_scores_high_and_a_trajectory_off_the_road_scores_zero() {
    use uniworld_model::metrics::pdm::score_scene;
    let mut scores = Vec::new();
    for seed in 0..12 {
        let meta = uniworld_model::world::scene::SyntheticScene::new(seed).meta;
        let expert: Vec<[f64; 3]> = meta.waypoints.iter().map(|w| [w.x, w.y, w.heading]).collect();
        let s = score_scene(&meta, &expert);
        let m = s.model();
        assert_eq!((m.nc, m.dac), (1.0, 1.0), "seed {seed}: the expert is collision-free and on the road: {m:?}");
        scores.push(m.score);
        // Veering 3 m per step to the right on a straight route: past the shoulder.
        if meta.maneuver != uniworld_model::world::road::Maneuver::Straight {
            continue;
        }
        let off: Vec<[f64; 3]> = expert.iter().enumerate().map(|(k, w)| [w[0], w[1] - 3.0 * (k + 1) as f64, w[2]]).collect();
        let o = score_scene(&meta, &off);
        assert_eq!(o.model().dac, 0.0, "seed {seed}: off-road: {:?}", o.model());
        assert_eq!(o.model().score, 0.0);
    }
    let mean = scores.iter().sum::<f64>() / scores.len() as f64;
    assert!(mean > 0.85, "expert PDMS {mean} ({scores:?})");
}
