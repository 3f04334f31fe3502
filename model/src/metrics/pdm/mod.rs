//! The NAVSIM v1.1 PDM score (metrics reference §1): interpolation of the 2 Hz waypoints,
//! LQR + kinematic bicycle simulation, the scorer's sub-metrics and their aggregation.

pub mod closed;
pub mod comfort;
pub mod interpolate;
pub mod scorer;
pub mod state;
pub mod synthetic;
pub mod tracker;

use scorer::{aggregate, PdmResult, ProposalMetrics, ScoringScene};
use state::EgoState;

/// Everything `pdm_score` computes for one scene: index 0 = the reference proposal
/// (PDM-Closed), index 1 = the model.
#[derive(Debug, Clone)]
pub struct SceneScore {
    pub simulated: [Vec<EgoState>; 2],
    pub metrics: [ProposalMetrics; 2],
    pub results: [PdmResult; 2],
}

impl SceneScore {
    /// The model's PDM results.
    pub fn model(&self) -> &PdmResult {
        &self.results[1]
    }
}

/// `pdm_score`: simulates the reference's and the model's 41-state references from the
/// initial state, scores both, normalises EP across them.
pub fn score_references(scene: &ScoringScene, initial: &EgoState, reference: &[EgoState], model: &[EgoState]) -> SceneScore {
    let sim = |r: &[EgoState]| tracker::simulate(initial, r).0;
    let simulated = [sim(reference), sim(model)];
    let metrics = [scene.evaluate(&simulated[0]), scene.evaluate(&simulated[1])];
    let r = aggregate(&[metrics[0].scores, metrics[1].scores]);
    SceneScore { simulated, metrics, results: [r[0], r[1]] }
}

/// `pdm_score` for 8 ego-frame waypoints of the model against a reference given as waypoints
/// too (e.g. a stand-in); both are interpolated the same way.
pub fn score_waypoints(
    scene: &ScoringScene,
    initial: &EgoState,
    t0_us: i64,
    reference_waypoints: &[[f64; 3]],
    model_waypoints: &[[f64; 3]],
) -> SceneScore {
    let reference = interpolate::reference_states(initial, t0_us, reference_waypoints);
    let model = interpolate::reference_states(initial, t0_us, model_waypoints);
    score_references(scene, initial, &reference, &model)
}

/// Where the PDM-Closed reference that normalises EP came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceSource {
    /// The scene's `pdm_closed_trajectory` (NAVSIM's metric cache).
    Cached,
    /// uniworld's own PDM-Closed, run on the scene.
    Computed,
}

impl ReferenceSource {
    pub fn name(self) -> &'static str {
        match self {
            ReferenceSource::Cached => "cached pdm_closed_trajectory",
            ReferenceSource::Computed => "computed PDM-Closed",
        }
    }
}

/// A scene ready for scoring: its scorer inputs and PDM-Closed reference (the scene's cached
/// one when it has it, else computed), made once for every trajectory scored on it.
pub struct ScenePdm {
    scene: ScoringScene,
    initial: EgoState,
    reference: Vec<EgoState>,
    source: ReferenceSource,
}

impl ScenePdm {
    pub fn new(meta: &crate::world::scene::SceneMeta) -> Self {
        let scene = synthetic::scoring_scene(meta);
        let initial = synthetic::initial_state(meta);
        let (reference, source) = match synthetic::cached_reference(meta) {
            Some(r) => (r, ReferenceSource::Cached),
            None => (closed::reference(&scene, &initial, meta.map.speed_limit), ReferenceSource::Computed),
        };
        Self { scene, initial, reference, source }
    }

    /// Which reference EP is normalised against.
    pub fn reference_source(&self) -> ReferenceSource {
        self.source
    }

    /// Scores 8 ego-frame waypoints against the PDM-Closed reference.
    pub fn score(&self, waypoints: &[[f64; 3]]) -> SceneScore {
        let model = interpolate::reference_states(&self.initial, synthetic::T0_US, waypoints);
        score_references(&self.scene, &self.initial, &self.reference, &model)
    }
}

/// Scores 8 ego-frame waypoints on a synthetic scene against its PDM-Closed reference.
pub fn score_scene(meta: &crate::world::scene::SceneMeta, waypoints: &[[f64; 3]]) -> SceneScore {
    ScenePdm::new(meta).score(waypoints)
}
