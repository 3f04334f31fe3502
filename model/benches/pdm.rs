//! PDM scoring speed (NAVSIM v1.1 definition): synthetic scenes scored per second, one thread,
//! split into the PDM-Closed reference (once per scene) and each scored trajectory.
//! Run: cargo bench -p uniworld-model --bench pdm

use std::time::Instant;
use uniworld_model::metrics::pdm::ScenePdm;
use uniworld_model::world::SyntheticScene;

fn main() {
    let metas: Vec<_> = (1000..1100).map(|s| SyntheticScene::new(s).meta).collect();
    let expert = |m: &uniworld_model::world::scene::SceneMeta| m.waypoints.iter().map(|w| [w.x, w.y, w.heading]).collect::<Vec<_>>();
    let t = Instant::now();
    let refs: Vec<ScenePdm> = metas.iter().map(ScenePdm::new).collect();
    let reference = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut total = 0.0;
    for (m, r) in metas.iter().zip(&refs) {
        total += r.score(&expert(m)).model().score;
    }
    let scoring = t.elapsed().as_secs_f64();
    let n = metas.len() as f64;
    println!(
        "PDM score, {} synthetic scenes (one thread): PDM-Closed reference {:.2} ms/scene, one trajectory {:.2} ms -> {:.1} scenes/s (reference + one trajectory); mean expert PDMS {:.3}",
        metas.len(),
        reference * 1e3 / n,
        scoring * 1e3 / n,
        n / (reference + scoring),
        total / n
    );
}
