//! The viewer's default layout: one branch's views, or the branches side by side.

use super::common::at;

/// One branch's views, laid out for 1600x1000 and up: the camera and the predicted frame beside
/// its ground truth on top; the ego-centred BEV large below, beside tabs of the other pictures
/// (map overview, attention mask and its generated part, codes, depth) and tabs of the plots.
fn branch_views(root: &str) -> rerun::blueprint::ContainerLike {
    use rerun::blueprint::{ContainerLike, Horizontal, Spatial2DView, Tabs, TextLogView, TimeSeriesView, Vertical};
    let name = |n: &str| if root.is_empty() { n.to_string() } else { format!("{root}: {n}") };
    let view = |n: &str, origin: &str| -> ContainerLike { Spatial2DView::new(name(n)).with_origin(at(root, origin)).into() };
    ContainerLike::from(
        Vertical::new([
            ContainerLike::from(Horizontal::new([
                view("camera history", "camera/context"),
                view("predicted frame", "prediction/frame"),
                view("ground truth frame", "prediction/ground_truth"),
            ])),
            ContainerLike::from(
                Horizontal::new([
                    view("BEV (ego-centred, 64 m)", "bev_ego"),
                    ContainerLike::from(Tabs::new([
                        view("attention mask: generated part", "attention/mask_detail"),
                        view("attention mask: whole sequence", "attention/mask"),
                        view("BEV: whole map", "bev"),
                        view("predicted codes", "prediction/codes"),
                        view("depth", "camera/dynamic"),
                    ])),
                    ContainerLike::from(Tabs::new([
                        TimeSeriesView::new(name("waypoints and frames"))
                            .with_origin(at(root, "metrics"))
                            .with_contents(["$origin/**", "- $origin/pdm/**"])
                            .into(),
                        TimeSeriesView::new(name("PDM score")).with_origin(at(root, "metrics/pdm")).into(),
                        TimeSeriesView::new(name("action-query attention")).with_origin(at(root, "attention/action_query")).into(),
                        TimeSeriesView::new(name("timing")).with_origin(at(root, "timing")).into(),
                        rerun::blueprint::StateTimelineView::new(name("phases (wall_time)")).with_origin(at(root, "timing/phase")).into(),
                        TextLogView::new(name("log")).with_origin(at(root, "log")).into(),
                    ])),
                ])
                .with_column_shares([0.4, 0.35, 0.25]),
            ),
        ])
        .with_row_shares([0.38, 0.62]),
    )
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
