//! The viewer's default layout: one branch's views, or the branches side by side.

use super::recorder::at;

/// One branch's views: camera, prediction vs GT, depth, BEV, attention, plots, log.
fn branch_views(root: &str) -> rerun::blueprint::ContainerLike {
    use rerun::blueprint::{ContainerLike, Grid, Horizontal, Spatial2DView, TextLogView, TimeSeriesView, Vertical};
    let name = |n: &str| if root.is_empty() { n.to_string() } else { format!("{root}: {n}") };
    ContainerLike::from(Vertical::new([
        ContainerLike::from(Horizontal::new([
            Spatial2DView::new(name("camera history")).with_origin(at(root, "camera/context")).into(),
            Spatial2DView::new(name("predicted frame")).with_origin(at(root, "prediction/frame")).into(),
            Spatial2DView::new(name("ground truth")).with_origin(at(root, "prediction/ground_truth")).into(),
            Spatial2DView::new(name("depth")).with_origin(at(root, "camera/dynamic")).into(),
        ])),
        ContainerLike::from(Horizontal::new([
            Spatial2DView::new(name("BEV")).with_origin(at(root, "bev")).into(),
            Spatial2DView::new(name("attention mask")).with_origin(at(root, "attention/mask")).into(),
            Spatial2DView::new(name("predicted codes")).with_origin(at(root, "prediction/codes")).into(),
            ContainerLike::from(Grid::new([
                TimeSeriesView::new(name("metrics")).with_origin(at(root, "metrics")).into(),
                TimeSeriesView::new(name("action-query attention")).with_origin(at(root, "attention/action_query")).into(),
                TimeSeriesView::new(name("timing")).with_origin(at(root, "timing")).into(),
                rerun::blueprint::StateTimelineView::new(name("phases (wall_time)")).with_origin(at(root, "timing/phase")).into(),
                TextLogView::new(name("log")).with_origin(at(root, "log")).into(),
            ])),
        ])),
    ]))
}

/// The default layout: one branch's views, or the branches side by side with the divergence
/// plots below.
pub fn blueprint(roots: &[String]) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{Blueprint, ContainerLike, Horizontal, TimePanel, TimeSeriesView, Vertical};
    // Open at the end of the rollout on sim_time: every waypoint and the last predicted frame
    // are on screen; scrub back from there.
    let time = TimePanel::new().with_timeline("sim_time").with_play_state(rerun::blueprint::components::PlayState::Following);
    let bp = match roots {
        [one] => Blueprint::new(branch_views(one)),
        many => Blueprint::new(Vertical::new([
            ContainerLike::from(Horizontal::new(many.iter().map(|r| branch_views(r)).collect::<Vec<_>>())),
            ContainerLike::from(Horizontal::new([TimeSeriesView::new("divergence between branches").with_origin("compare").into()])),
        ])),
    };
    bp.with_time_panel(time)
}
