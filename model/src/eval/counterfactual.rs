//! Counterfactual inputs (`eval --counterfactual`): a rollout run with one of its inputs taken
//! from another scene, so that the table shows what a model's plan and frames rest on. A plan
//! that stays put when the camera history is another scene's does not look at the camera, and
//! then no change to the visual tokens (depth fused into them included) can move it.

use crate::bail;
use crate::error::Result;
use crate::pipeline::prepare::Prepared;
use std::str::FromStr;

/// Which input comes from the other scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Counterfactual {
    /// The camera history: every history frame's codes (context and dynamic, the current
    /// frame's included) and the context depth maps; the ego status stays the scene's own.
    History,
    /// The ego status (speed, acceleration, driving command); the camera history stays.
    Ego,
    /// No other scene: the model reads its ego velocity and acceleration as 0 (the command
    /// stays; the constant-velocity waypoint prior keeps the true speed), so the plan's
    /// residual rests on the camera history alone (what `train --ego-dropout` trains for).
    NoKinematics,
}

impl Counterfactual {
    pub fn name(self) -> &'static str {
        match self {
            Counterfactual::History => "history",
            Counterfactual::Ego => "ego",
            Counterfactual::NoKinematics => "no-kinematics",
        }
    }

    /// How the row's name ends (after the model and depth mode).
    pub fn row_name(self) -> &'static str {
        match self {
            Counterfactual::History => "history from another scene",
            Counterfactual::Ego => "ego from another scene",
            Counterfactual::NoKinematics => "ego kinematics hidden",
        }
    }

    /// Whether the row takes an input from another scene.
    pub fn needs_donor(self) -> bool {
        self != Counterfactual::NoKinematics
    }

    /// What the row's rollout saw, for the table's description.
    pub fn describe(self) -> &'static str {
        match self {
            Counterfactual::History => {
                "camera history (every history frame's codes and the context depth) from the donor scene (eval: the next of the set), ego status its own"
            }
            Counterfactual::Ego => "ego status (speed, acceleration, command) from the donor scene (eval: the next of the set), camera history its own",
            Counterfactual::NoKinematics => {
                "ego velocity and acceleration hidden from the model (read as 0; command kept; the constant-velocity prior keeps the true speed), camera history its own"
            }
        }
    }
}

impl FromStr for Counterfactual {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "history" => Ok(Counterfactual::History),
            "ego" => Ok(Counterfactual::Ego),
            "no-kinematics" => Ok(Counterfactual::NoKinematics),
            _ => Err(format!("`{s}`: expected history, ego or no-kinematics")),
        }
    }
}

/// `own`'s rollout inputs with `what` taken from `donor` (prepared by the same model, so the
/// sequences share their layout and prompts; none for `NoKinematics`). The ground-truth frames
/// stay `own`'s: the row is scored against the scene it stands for.
pub fn with_input_of(own: &Prepared, donor: Option<&Prepared>, what: Counterfactual) -> Result<Prepared> {
    let donor = || -> Result<&Prepared> {
        let Some(donor) = donor else { bail!("counterfactual {}: needs another scene to take the input from", what.name()) };
        let layout = |p: &Prepared| p.sequence.segments.iter().map(|s| (s.kind, s.start, s.len)).collect::<Vec<_>>();
        if own.scheme != donor.scheme || own.prompts != donor.prompts || layout(own) != layout(donor) {
            bail!(
                "counterfactual {}: the other scene's sequence does not share this one's layout (scheme {} vs {}, prompts {} vs {})",
                what.name(),
                own.scheme,
                donor.scheme,
                own.prompts,
                donor.prompts
            );
        }
        Ok(donor)
    };
    Ok(match what {
        Counterfactual::History => {
            let donor = donor()?;
            Prepared {
                sequence: donor.sequence.clone(),
                ids: donor.ids.clone(),
                history: donor.history.clone(),
                context_depth: donor.context_depth.clone(),
                ..own.clone()
            }
        }
        Counterfactual::Ego => {
            let donor = donor()?;
            Prepared { ego: donor.ego.clone(), ego_feature: donor.ego_feature, ..own.clone() }
        }
        Counterfactual::NoKinematics => Prepared { kinematics_hidden: true, ..own.clone() },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::DepthMode;
    use crate::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
    use crate::pipeline::prepare::prepare;
    use crate::vla::scheme::Scheme;
    use crate::vla::sequence::SegmentKind;
    use crate::vla::Config;

    fn prepared(cfg: &Config, seed: u64) -> Prepared {
        let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, cfg, 0, DecodeContext::Causal).unwrap();
        prepare(&crate::world::generate(seed), cfg, &mut codec, DepthMode::Paper).unwrap()
    }

    fn ids(p: &Prepared) -> Vec<u32> {
        p.ids.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn rows(p: &Prepared, visual: bool) -> Vec<u32> {
        let all = ids(p);
        p.sequence
            .segments
            .iter()
            .filter(|s| matches!(s.kind, SegmentKind::ContextFrame | SegmentKind::DynamicFrame | SegmentKind::FrameSlot) == visual)
            .flat_map(|s| all[s.start..s.start + s.len].to_vec())
            .collect()
    }

    #[test]
    fn history_swaps_the_camera_rows_and_depth_and_keeps_the_rest() {
        let cfg = Config::tiny();
        let (a, b) = (prepared(&cfg, 1000), prepared(&cfg, 1001));
        assert_ne!(rows(&a, true), rows(&b, true), "two scenes with the same codes prove nothing");
        let h = with_input_of(&a, Some(&b), Counterfactual::History).unwrap();
        assert_eq!(rows(&h, true), rows(&b, true));
        assert_eq!(rows(&h, false), rows(&a, false));
        assert_eq!(h.history.current_dynamic, b.history.current_dynamic);
        assert_eq!(h.ego_feature, a.ego_feature);
        let depth = |p: &Prepared| p.context_depth.as_ref().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(depth(&h), depth(&b));
        assert!(std::sync::Arc::ptr_eq(&h.dynamic_frames, &a.dynamic_frames), "ground truth stays the scene's own");
    }

    #[test]
    fn ego_swaps_the_ego_status_only() {
        let cfg = Config::tiny();
        let (a, b) = (prepared(&cfg, 1000), prepared(&cfg, 1002));
        assert_ne!(a.ego_feature, b.ego_feature);
        let e = with_input_of(&a, Some(&b), Counterfactual::Ego).unwrap();
        assert_eq!(e.ego_feature, b.ego_feature);
        assert_eq!(e.ego.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.ego_feature.to_vec());
        assert_eq!(ids(&e), ids(&a));
    }

    #[test]
    fn a_donor_of_another_layout_is_refused_by_name() {
        let cfg = Config::tiny();
        let a = prepared(&cfg, 1000);
        let b = prepared(&cfg.clone().with_scheme(Scheme::A), 1001);
        let Err(err) = with_input_of(&a, Some(&b), Counterfactual::History) else {
            panic!("a scheme A donor for a scheme E scene was taken")
        };
        let err = err.to_string();
        assert!(err.contains("counterfactual history") && err.contains("layout"), "{err}");
        assert_eq!("ego".parse::<Counterfactual>(), Ok(Counterfactual::Ego));
        assert_eq!("no-kinematics".parse::<Counterfactual>(), Ok(Counterfactual::NoKinematics));
        assert!("camera".parse::<Counterfactual>().unwrap_err().contains("history, ego or no-kinematics"));
    }

    #[test]
    fn no_kinematics_hides_velocity_and_acceleration_from_the_model_only() {
        let cfg = Config::tiny();
        let a = prepared(&cfg, 1000);
        assert!(a.ego_feature[..4].iter().any(|&v| v != 0.0), "a moving ego proves something");
        let n = with_input_of(&a, None, Counterfactual::NoKinematics).unwrap();
        let seen = n.model_ego().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(seen[..4], [0.0; 4]);
        assert_eq!(seen[4..], a.ego_feature[4..], "the command stays");
        assert_eq!(n.ego_feature, a.ego_feature, "the prior and the record keep the true status");
        assert_eq!(a.model_ego().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(), a.ego_feature.to_vec());
        assert_eq!(ids(&n), ids(&a));
        let Err(err) = with_input_of(&a, None, Counterfactual::Ego) else { panic!("an ego swap without another scene was taken") };
        let err = err.to_string();
        assert!(err.contains("ego") && err.contains("another scene"), "{err}");
    }
}
