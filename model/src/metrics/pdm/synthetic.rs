//! A scene (synthetic or exported from NAVSIM) as the PDM scorer's inputs (metrics reference
//! §2): map polygons by layer, the route centreline and lanes, 51 observation frames from t
//! (10 Hz, only the states each agent is observed in), the ego at t.

use super::scorer::{MapLayer, MapPolygon, ObjectType, ObservedObject, ScoringScene};
use super::state::EgoState;
use crate::world::geometry::Path;
use crate::world::road::PolygonKind;
use crate::world::scene::SceneMeta;
use crate::world::traffic::{AgentKind, CURRENT};
use geo::{LineString, Polygon};

/// A fixed epoch for the scene's t (NAVSIM-style µs timestamps; SE(2)/time invariant).
pub const T0_US: i64 = 1_630_335_846_019_773;

/// Observation frames the scorer reads (t .. t+5 s).
pub const OBSERVATION_FRAMES: usize = 51;

pub fn scoring_scene(meta: &SceneMeta) -> ScoringScene {
    let map = meta
        .map
        .polygons
        .iter()
        .map(|p| MapPolygon {
            token: p.id.clone(),
            layer: match p.kind {
                PolygonKind::Roadblock => MapLayer::Roadblock,
                PolygonKind::Lane => MapLayer::Lane,
                PolygonKind::LaneConnector => MapLayer::LaneConnector,
                PolygonKind::Intersection => MapLayer::Intersection,
                PolygonKind::CarparkArea => MapLayer::CarparkArea,
            },
            polygon: Polygon::new(
                LineString::from(p.points.iter().chain(p.points.first()).map(|q| (q[0], q[1])).collect::<Vec<_>>()),
                vec![],
            ),
        })
        .collect();
    let observation = (CURRENT..(CURRENT + OBSERVATION_FRAMES).min(meta.ego_states.len()))
        .map(|i| {
            meta.agents
                .iter()
                .filter(|a| a.states[i].valid)
                .map(|a| {
                    let s = &a.states[i];
                    ObservedObject {
                        token: a.id.clone(),
                        kind: object_type(a.kind),
                        x: s.x,
                        y: s.y,
                        heading: s.heading,
                        length: a.length,
                        width: a.width,
                        height: a.height,
                        vx: s.vx,
                        vy: s.vy,
                    }
                })
                .collect()
        })
        .collect();
    ScoringScene {
        map,
        route_lane_ids: meta.map.route_lane_ids.clone(),
        centerline: Path::new(meta.map.route_centerline.clone()),
        observation,
    }
}

/// The scorer's class of an agent kind (a parked vehicle is a vehicle that does not move).
pub fn object_type(kind: AgentKind) -> ObjectType {
    match kind {
        AgentKind::Vehicle | AgentKind::ParkedVehicle => ObjectType::Vehicle,
        AgentKind::Pedestrian => ObjectType::Pedestrian,
        AgentKind::Bicycle => ObjectType::Bicycle,
        AgentKind::TrafficCone => ObjectType::TrafficCone,
        AgentKind::Barrier => ObjectType::Barrier,
        AgentKind::CzoneSign => ObjectType::CzoneSign,
        AgentKind::GenericObject => ObjectType::GenericObject,
    }
}

/// NAVSIM's cached PDM-Closed trajectory as the tracker's reference: poses only (the tracker
/// fits its velocity and curvature profiles to the poses), at the scene's t + 0.1·k.
pub fn cached_reference(meta: &SceneMeta) -> Option<Vec<EgoState>> {
    meta.pdm_closed_trajectory
        .as_ref()
        .map(|t| t.iter().map(|p| EgoState { x: p.x, y: p.y, heading: p.heading, ..Default::default() }).collect())
}

/// The ego at t as NAVSIM builds it: steering, yaw rate and its derivative zero.
pub fn initial_state(meta: &SceneMeta) -> EgoState {
    let e = meta.current_ego();
    EgoState {
        x: e.x,
        y: e.y,
        heading: e.heading,
        velocity_x: e.vx,
        velocity_y: e.vy,
        acceleration_x: e.ax,
        acceleration_y: e.ay,
        ..Default::default()
    }
}
