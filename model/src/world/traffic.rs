//! Agents and the ego expert: lane-following vehicles with IDM car-following, parked cars,
//! and an ego that follows its route with IDM speed control inside comfort limits.

use super::geometry::{Path, Pose2};
use super::road::{LaneRole, Maneuver, RoadMap, SHOULDER};
use geo::{Intersects, LineString, Polygon};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Simulation step: the camera's 10 Hz.
pub const DT: f64 = 0.1;
/// Index of the current frame t among the simulated states (t-1.9 ... t are 0..=19).
pub const CURRENT: usize = 19;
/// States simulated: t-1.9 ... t+5.0 (the PDM scorer observes agents up to 5 s).
pub const N_STATES: usize = 70;

/// nuPlan's Chrysler Pacifica, as NAVSIM scores it.
pub mod ego_dims {
    pub const LENGTH: f64 = 5.176;
    pub const WIDTH: f64 = 2.297;
    pub const HEIGHT: f64 = 1.777;
    pub const REAR_AXLE_TO_CENTER: f64 = 1.461;
    pub const REAR_AXLE_TO_FRONT: f64 = 4.049;
    pub const WHEEL_BASE: f64 = 3.089;
}

/// What an agent is: nuPlan's tracked-object classes (scene format v2) plus the synthetic
/// world's parked vehicle (v1), which is a vehicle that does not move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    Vehicle,
    ParkedVehicle,
    Pedestrian,
    Bicycle,
    TrafficCone,
    Barrier,
    CzoneSign,
    GenericObject,
}

impl AgentKind {
    /// Static objects (cones, barriers, construction-zone signs, generic objects): NAVSIM
    /// halves NC instead of zeroing it when the ego hits one.
    pub fn is_static_object(self) -> bool {
        matches!(self, AgentKind::TrafficCone | AgentKind::Barrier | AgentKind::CzoneSign | AgentKind::GenericObject)
    }
    pub fn name(self) -> &'static str {
        match self {
            AgentKind::Vehicle => "vehicle",
            AgentKind::ParkedVehicle => "parked_vehicle",
            AgentKind::Pedestrian => "pedestrian",
            AgentKind::Bicycle => "bicycle",
            AgentKind::TrafficCone => "traffic_cone",
            AgentKind::Barrier => "barrier",
            AgentKind::CzoneSign => "czone_sign",
            AgentKind::GenericObject => "generic_object",
        }
    }
}

fn observed() -> bool {
    true
}

fn is_observed(valid: &bool) -> bool {
    *valid
}

/// One state of an agent: box centre pose and velocity, scene frame.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct AgentState {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub vx: f64,
    pub vy: f64,
    /// Whether the agent exists at this time (v2): a real track is seen for part of the window
    /// only, and an unobserved state is neither drawn nor scored. Absent means observed.
    #[serde(default = "observed", skip_serializing_if = "is_observed")]
    pub valid: bool,
}

/// Ego rear-axle state: pose in the scene frame, velocity and acceleration in the body frame.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
pub struct EgoState {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub vx: f64,
    pub vy: f64,
    pub ax: f64,
    pub ay: f64,
}

impl EgoState {
    pub fn pose(&self) -> Pose2 {
        Pose2::new(self.x, self.y, self.heading)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AgentTrack {
    pub id: String,
    pub kind: AgentKind,
    pub length: f64,
    pub width: f64,
    pub height: f64,
    /// One state per simulated time (N_STATES).
    pub states: Vec<AgentState>,
}

/// IDM parameters (Treiber et al.).
#[derive(Debug, Clone, Copy)]
struct Idm {
    accel: f64,
    decel: f64,
    min_gap: f64,
    headway: f64,
}

const IDM: Idm = Idm { accel: 1.2, decel: 2.0, min_gap: 3.0, headway: 1.4 };
/// Lateral acceleration the expert accepts in curves (m/s^2).
const LAT_ACCEL: f64 = 2.0;
const MAX_BRAKE: f64 = 6.0;

fn idm_accel(v: f64, v0: f64, lead: Option<(f64, f64)>) -> f64 {
    let free = 1.0 - (v / v0.max(0.1)).powi(4);
    let interaction = match lead {
        Some((gap, v_lead)) => {
            let s_star = IDM.min_gap + (v * IDM.headway + v * (v - v_lead) / (2.0 * (IDM.accel * IDM.decel).sqrt())).max(0.0);
            (s_star / gap.max(0.1)).powi(2)
        }
        None => 0.0,
    };
    (IDM.accel * (free - interaction)).clamp(-MAX_BRAKE, IDM.accel)
}

/// Something that moves along a path by arc length.
#[derive(Debug, Clone)]
struct Mover {
    path: Path,
    s: f64,
    v: f64,
    a: f64,
    cruise: f64,
    /// Arc-length offset from the path point to the box centre (ego: rear axle to centre).
    center_offset: f64,
    length: f64,
    width: f64,
    curve_limited: bool,
}

impl Mover {
    fn center(&self) -> Pose2 {
        let p = self.path.sample(self.s);
        p.compose(&Pose2::new(self.center_offset, 0.0, 0.0))
    }

    /// Desired speed: cruise, limited by the curvature ahead with comfortable braking.
    fn desired_speed(&self) -> f64 {
        if !self.curve_limited {
            return self.cruise;
        }
        let mut v = self.cruise;
        for i in 0..=10 {
            let d = i as f64 * 4.0;
            let k = self.path.curvature_at(self.s + d).abs();
            if k > 1e-4 {
                v = v.min(((LAT_ACCEL / k) + 2.0 * 1.5 * d).sqrt());
            }
        }
        v
    }
}

/// A thing others must not run into: its centre pose, size and speed.
#[derive(Debug, Clone, Copy)]
struct Obstacle {
    pose: Pose2,
    length: f64,
    width: f64,
    speed: f64,
}

/// Gap and speed of the nearest obstacle ahead of `m` within its lane corridor.
fn find_lead(m: &Mover, self_index: usize, obstacles: &[Obstacle]) -> Option<(f64, f64)> {
    let front = m.center_offset + m.length / 2.0;
    let mut best: Option<(f64, f64)> = None;
    for (j, o) in obstacles.iter().enumerate() {
        if j == self_index {
            continue;
        }
        let p = m.path.project(o.pose.x, o.pose.y);
        let ahead = p.s - m.s;
        if !(0.0..=90.0).contains(&ahead) || p.lateral.abs() > (m.width + o.width) / 2.0 + 0.5 {
            continue;
        }
        // Past the end of the path the projection clamps: ignore those.
        if p.s >= m.path.length() - 0.5 {
            continue;
        }
        let gap = ahead - front - o.length / 2.0;
        let v_lead = o.speed * (o.pose.heading - p.heading).cos();
        if best.is_none_or(|(g, _)| gap < g) {
            best = Some((gap, v_lead));
        }
    }
    best
}

/// Output of the traffic simulation, in the map's frame.
#[derive(Debug, Clone)]
pub struct Traffic {
    pub ego: Vec<EgoState>,
    pub agents: Vec<AgentTrack>,
}

struct AgentSpec {
    id: String,
    kind: AgentKind,
    mover: Mover,
    height: f64,
}

fn vehicle_size(rng: &mut impl Rng) -> (f64, f64, f64) {
    if rng.random_bool(0.15) {
        (rng.random_range(7.0..10.0), 2.5, rng.random_range(2.6..3.2)) // truck / bus
    } else {
        (rng.random_range(4.2..5.0), rng.random_range(1.8..2.0), rng.random_range(1.4..1.7))
    }
}

/// Places agents, simulates N_STATES steps, and removes agents whose presence would make the
/// expert collide (then simulates again), so that the expert's drive is always collision-free.
pub fn simulate(map: &RoadMap, rng: &mut impl Rng) -> Traffic {
    let cruise = rng.random_range(6.0..14.0);
    let v_init = if rng.random_bool(0.1) { 0.0 } else { cruise * rng.random_range(0.6..1.0) };
    // Where the ego is at t: a turn should fall inside the 4 s horizon.
    let junction_s = map.junction_frame.map(|f| map.route.project(f.x, f.y).s);
    let s_now = match (map.maneuver, junction_s) {
        (Maneuver::Straight, None) => rng.random_range(35.0..130.0),
        (_, Some(js)) => js - rng.random_range(12.0..55.0),
        (_, None) => 60.0,
    };
    let s_init = (s_now - v_init * 1.9).max(5.0);
    let ego = Mover {
        path: map.route.clone(),
        s: s_init,
        v: v_init,
        a: 0.0,
        cruise,
        center_offset: ego_dims::REAR_AXLE_TO_CENTER,
        length: ego_dims::LENGTH,
        width: ego_dims::WIDTH,
        curve_limited: true,
    };

    let mut specs: Vec<AgentSpec> = Vec::new();
    let mut next_id = 0usize;
    let mut add = |specs: &mut Vec<AgentSpec>, kind, mover: Mover, height| {
        specs.push(AgentSpec { id: format!("agent_{next_id:03}"), kind, mover, height });
        next_id += 1;
    };
    let stalled = map.maneuver == Maneuver::Straight && rng.random_bool(0.12);
    for lane in &map.traffic_lanes {
        let len = lane.path.length();
        let reference = lane.path.project(map.route.sample(s_init).x, map.route.sample(s_init).y).s;
        let count = rng.random_range(0..=3usize);
        let mut taken: Vec<f64> = vec![];
        if lane.role == LaneRole::Ego {
            taken.push(reference); // the ego itself
        }
        for _ in 0..count {
            let s = match lane.role {
                LaneRole::Ego => {
                    reference + if rng.random_bool(0.7) { rng.random_range(18.0..60.0) } else { -rng.random_range(15.0..35.0) }
                }
                LaneRole::Oncoming => reference - rng.random_range(-20.0..100.0),
                LaneRole::SameDirection => reference + rng.random_range(-40.0..90.0),
                // Crossing-road traffic leaves the junction (at mid-path); it never crosses the main road.
                LaneRole::LeavingJunction => rng.random_range(len / 2.0 + 15.0..len - 10.0),
            };
            if s < 2.0 || s > len - 10.0 || taken.iter().any(|&t| (t - s).abs() < 14.0) {
                continue;
            }
            taken.push(s);
            let (l, w, h) = vehicle_size(rng);
            let lane_cruise = rng.random_range(5.0..13.0);
            let mover = Mover {
                path: lane.path.clone(),
                s,
                v: lane_cruise * rng.random_range(0.7..1.0),
                a: 0.0,
                cruise: lane_cruise,
                center_offset: 0.0,
                length: l,
                width: w,
                curve_limited: true,
            };
            add(&mut specs, AgentKind::Vehicle, mover, h);
        }
        if lane.role == LaneRole::Ego && stalled {
            let s = reference + rng.random_range(45.0..80.0);
            if s < len - 10.0 && !taken.iter().any(|&t| (t - s).abs() < 14.0) {
                let (l, w, h) = vehicle_size(rng);
                let mover = Mover {
                    path: lane.path.clone(),
                    s,
                    v: 0.0,
                    a: 0.0,
                    cruise: 0.0,
                    center_offset: 0.0,
                    length: l,
                    width: w,
                    curve_limited: false,
                };
                add(&mut specs, AgentKind::ParkedVehicle, mover, h);
            }
        }
    }
    // Parked cars on the main road's shoulders.
    let main = &map.strips[0];
    let (r, l) = main.half_widths();
    for side in [-1.0, 1.0] {
        let offset = if side < 0.0 { -(r - SHOULDER / 2.0) } else { l - SHOULDER / 2.0 };
        let shoulder_path = main.centerline.offset(offset);
        let mut s = rng.random_range(10.0..40.0);
        while s < main.centerline.length() - 10.0 {
            if rng.random_bool(0.25) {
                let (length, width, height) = (rng.random_range(4.2..4.9), rng.random_range(1.75..1.9), rng.random_range(1.4..1.6));
                let mut p = shoulder_path.clone();
                if side > 0.0 {
                    p = p.reversed();
                }
                let ps = if side > 0.0 { p.length() - s } else { s };
                let mover = Mover { path: p, s: ps, v: 0.0, a: 0.0, cruise: 0.0, center_offset: 0.0, length, width, curve_limited: false };
                add(&mut specs, AgentKind::ParkedVehicle, mover, height);
            }
            s += rng.random_range(7.0..25.0);
        }
    }

    loop {
        let result = run(&ego, &specs);
        let conflicting: Vec<usize> = (0..specs.len()).filter(|&i| conflicts_with_ego(&result.ego, &result.agents[i])).collect();
        if conflicting.is_empty() {
            return result;
        }
        // Remove the first offender and simulate again: the expert's speed depends on who is there.
        let drop = conflicting[0];
        specs.remove(drop);
    }
}

fn run(ego_init: &Mover, specs: &[AgentSpec]) -> Traffic {
    let mut ego = ego_init.clone();
    let mut movers: Vec<Mover> = specs.iter().map(|s| s.mover.clone()).collect();
    let mut ego_states = Vec::with_capacity(N_STATES);
    let mut agent_states: Vec<Vec<AgentState>> = vec![Vec::with_capacity(N_STATES); specs.len()];
    for _ in 0..N_STATES {
        // Record the current state.
        let rear = ego.path.sample(ego.s);
        let kappa = ego.path.curvature_at(ego.s + 0.5);
        ego_states.push(EgoState { x: rear.x, y: rear.y, heading: rear.heading, vx: ego.v, vy: 0.0, ax: ego.a, ay: ego.v * ego.v * kappa });
        let mut obstacles = Vec::with_capacity(movers.len() + 1);
        for (i, m) in movers.iter().enumerate() {
            let c = m.center();
            agent_states[i].push(AgentState {
                x: c.x,
                y: c.y,
                heading: c.heading,
                vx: m.v * c.heading.cos(),
                vy: m.v * c.heading.sin(),
                valid: true,
            });
            obstacles.push(Obstacle { pose: c, length: m.length, width: m.width, speed: m.v });
        }
        let ego_center = ego.center();
        obstacles.push(Obstacle { pose: ego_center, length: ego.length, width: ego.width, speed: ego.v });
        let ego_index = obstacles.len() - 1;

        // Decide every acceleration from the same snapshot, then integrate.
        let ego_a = idm_accel(ego.v, ego.desired_speed(), find_lead(&ego, ego_index, &obstacles));
        let accels: Vec<f64> = movers
            .iter()
            .enumerate()
            .map(|(i, m)| if m.cruise == 0.0 { 0.0 } else { idm_accel(m.v, m.desired_speed(), find_lead(m, i, &obstacles)) })
            .collect();
        // Jerk limit on the expert keeps it comfortable.
        let ego_a = ego.a + (ego_a - ego.a).clamp(-8.0 * DT, 3.0 * DT);
        advance(&mut ego, ego_a);
        for (m, a) in movers.iter_mut().zip(accels) {
            advance(m, a);
        }
    }
    let agents = specs
        .iter()
        .zip(agent_states)
        .map(|(s, states)| AgentTrack {
            id: s.id.clone(),
            kind: s.kind,
            length: s.mover.length,
            width: s.mover.width,
            height: s.height,
            states,
        })
        .collect();
    Traffic { ego: ego_states, agents }
}

fn advance(m: &mut Mover, a: f64) {
    let v_new = (m.v + a * DT).max(0.0);
    m.s += 0.5 * (m.v + v_new) * DT;
    m.a = (v_new - m.v) / DT;
    m.v = v_new;
}

/// Box polygon from a centre pose.
pub fn box_polygon(center: &Pose2, length: f64, width: f64) -> Polygon<f64> {
    let c = center.box_corners(0.0, length, width);
    Polygon::new(LineString::from(vec![c[0], c[1], c[2], c[3], c[0]]), vec![])
}

/// The ego's footprint polygon for a rear-axle pose.
pub fn ego_polygon(rear_axle: &Pose2, margin: f64) -> Polygon<f64> {
    let c = rear_axle.box_corners(ego_dims::REAR_AXLE_TO_CENTER, ego_dims::LENGTH + 2.0 * margin, ego_dims::WIDTH + 2.0 * margin);
    Polygon::new(LineString::from(vec![c[0], c[1], c[2], c[3], c[0]]), vec![])
}

/// Whether the agent's box touches the ego's (grown by 0.25 m) at any simulated time.
pub fn conflicts_with_ego(ego: &[EgoState], agent: &AgentTrack) -> bool {
    ego.iter().zip(&agent.states).any(|(e, a)| {
        let ep = e.pose();
        let d2 = (ep.x - a.x).powi(2) + (ep.y - a.y).powi(2);
        d2 < 400.0 && ego_polygon(&ep, 0.25).intersects(&box_polygon(&Pose2::new(a.x, a.y, a.heading), agent.length, agent.width))
    })
}
