//! The generation schemes of the paper's Table 4: in which order a rollout predicts future
//! frames and actions after the prompt, as plans of steps over time (tenths of a second).

/// Generation scheme: the order of future frames and actions after the prompt (paper Table 4).
/// Only E exists in upstream's code; A–D have nothing but their one-line names in the paper,
/// so their layouts here are uniworld's reading of those names (`Scheme::reading`), built on
/// the same token vocabulary, mask rule and heads as E. Times are in tenths of a second after t;
/// the doc lines below describe the 4 s (8-waypoint) rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Scheme {
    /// Cross-frequency alternation: frames at 1 Hz, actions at 2 Hz (two waypoints per frame).
    A,
    /// High-frequency actions–frames: [frame, action] pairs at 10 Hz (40 pairs over 4 s).
    B,
    /// Hybrid dense-then-coarse: 10 Hz pairs over the first second, then 2 Hz pairs.
    C,
    /// Sliding 1 s action windows: a 2 Hz frame, then the two waypoints of the next second.
    D,
    /// 2 Hz aligned interleaving (upstream `navsim_alt`): [frame k, action k] x 8.
    #[default]
    E,
}

/// One step of a scheme's rollout: a frame slot holding the frame at `input` (tenths of a
/// second after t; 0 = the current frame) whose logits predict the frame at `frame`, then one
/// action group `<|act|> q… <|act|>` predicting the waypoints at `waypoints`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StepPlan {
    pub input: u32,
    pub frame: u32,
    pub waypoints: Vec<u32>,
}

/// The 2 Hz waypoint times t+0.5 … t+0.5n s, in tenths (NAVSIM: n = 8, up to 4 s).
pub fn waypoint_tenths(n: usize) -> Vec<u32> {
    (1..=n as u32).map(|k| 5 * k).collect()
}

impl Scheme {
    pub const ALL: [Scheme; 5] = [Scheme::A, Scheme::B, Scheme::C, Scheme::D, Scheme::E];

    pub fn letter(self) -> &'static str {
        match self {
            Scheme::A => "A",
            Scheme::B => "B",
            Scheme::C => "C",
            Scheme::D => "D",
            Scheme::E => "E",
        }
    }

    /// The paper's name (Table 4).
    pub fn paper_name(self) -> &'static str {
        match self {
            Scheme::A => "cross-frequency alternation",
            Scheme::B => "high-frequency actions-frames (10 Hz)",
            Scheme::C => "hybrid dense-then-coarse",
            Scheme::D => "sliding 1 s action windows",
            Scheme::E => "2 Hz aligned interleaving",
        }
    }

    /// How the layout reads the name (E: upstream's code; A–D: uniworld's reading), for 4 s.
    pub fn reading(self) -> &'static str {
        match self {
            Scheme::A => "uniworld's reading: 4 x [frame at 1 Hz, action group of the 2 waypoints up to that frame]",
            Scheme::B => "uniworld's reading: 40 x [frame, waypoint] at 10 Hz; scored on the 2 Hz waypoints",
            Scheme::C => "uniworld's reading: 10 x [frame, waypoint] at 10 Hz over 0-1 s, then 6 x [frame, waypoint] at 2 Hz",
            Scheme::D => "uniworld's reading: 8 x [frame at 2 Hz, action group of the next 1 s (2 waypoints, the last clipped at 4 s)]; each time's latest prediction is scored",
            Scheme::E => "upstream navsim_alt: 8 x [frame, waypoint] at 2 Hz",
        }
    }

    /// The steps of a rollout over `waypoints` 2 Hz waypoints (horizon 0.5 · waypoints s).
    pub fn plan(self, waypoints: usize) -> Vec<StepPlan> {
        let horizon = 5 * waypoints as u32;
        let pair = |input: u32, frame: u32| StepPlan { input, frame, waypoints: vec![frame] };
        let within = |times: [u32; 2]| times.into_iter().filter(|&w| w <= horizon).collect::<Vec<_>>();
        match self {
            Scheme::A => (0..horizon.div_ceil(10))
                .map(|k| StepPlan { input: 10 * k, frame: (10 * (k + 1)).min(horizon), waypoints: within([10 * k + 5, 10 * k + 10]) })
                .collect(),
            Scheme::B => (0..horizon).map(|k| pair(k, k + 1)).collect(),
            Scheme::C => {
                let dense = horizon.min(10);
                (0..dense).map(|k| pair(k, k + 1)).chain((dense..horizon).step_by(5).map(|t| pair(t, t + 5))).collect()
            }
            Scheme::D => (0..waypoints as u32)
                .map(|k| StepPlan { input: 5 * k, frame: 5 * (k + 1), waypoints: within([5 * (k + 1), 5 * (k + 2)]) })
                .collect(),
            Scheme::E => (0..waypoints as u32).map(|k| pair(5 * k, 5 * (k + 1))).collect(),
        }
    }

    /// The waypoint time (tenths) of each action query a rollout uses, in order of prediction.
    pub fn query_tenths(self, waypoints: usize) -> Vec<u32> {
        self.plan(waypoints).into_iter().flat_map(|s| s.waypoints).collect()
    }

    /// Action queries a rollout uses: one per predicted waypoint.
    pub fn queries(self, waypoints: usize) -> usize {
        self.query_tenths(waypoints).len()
    }

    /// For each 2 Hz waypoint, the query whose prediction is scored: the latest one made for
    /// that time (it has seen the most frames).
    pub fn scored_queries(self, waypoints: usize) -> Vec<usize> {
        let times = self.query_tenths(waypoints);
        waypoint_tenths(waypoints)
            .into_iter()
            .map(|t| times.iter().rposition(|&w| w == t).expect("every scheme predicts each 2 Hz waypoint"))
            .collect()
    }
}

impl std::str::FromStr for Scheme {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Scheme::ALL
            .into_iter()
            .find(|x| x.letter().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| format!("unknown scheme `{s}` (known: A, B, C, D, E)"))
    }
}

impl std::fmt::Display for Scheme {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.letter())
    }
}

/// Seconds of a time in tenths.
pub fn seconds(tenths: u32) -> f64 {
    tenths as f64 / 10.0
}
