//! The viewer's default layout: one branch's views, or `compare`'s branches in one picture.

use super::common::at;

/// The camera history without the attention overlays (they have their own tabs).
fn camera_history(name: String, root: &str) -> rerun::blueprint::ContainerLike {
    rerun::blueprint::Spatial2DView::new(name)
        .with_origin(at(root, "camera/context"))
        .with_contents(["$origin/**", "- $origin/image/attention", "- $origin/image/frame_pass_attention"])
        .into()
}

/// A branch's predicted frame without its uncertainty overlay (its own tab).
fn predicted_frame(name: String, root: &str) -> rerun::blueprint::ContainerLike {
    rerun::blueprint::Spatial2DView::new(name)
        .with_origin(at(root, "prediction/frame"))
        .with_contents(["$origin/**", "- $origin/uncertainty"])
        .into()
}

/// One branch's views, laid out for 1600x1000 and up: the camera and the predicted frame beside
/// its ground truth on top; the ego-centred BEV large below, beside tabs of the other pictures
/// (map overview, attention mask and its generated part, codes, depth) and tabs of the plots.
fn branch_views(root: &str) -> rerun::blueprint::ContainerLike {
    use rerun::blueprint::{ContainerLike, Horizontal, Spatial2DView, Tabs, TextLogView, TimeSeriesView, Vertical};
    let name = |n: &str| if root.is_empty() { n.to_string() } else { format!("{root}: {n}") };
    let view = |n: &str, origin: &str| -> ContainerLike { Spatial2DView::new(name(n)).with_origin(at(root, origin)).into() };
    // One picture with one of its overlays left out.
    let without = |n: &str, origin: &str, hidden: &str| -> ContainerLike {
        Spatial2DView::new(name(n))
            .with_origin(at(root, origin))
            .with_contents(["$origin/**".to_string(), format!("- $origin/{hidden}")])
            .into()
    };
    let tensor =
        |n: &str, origin: &str| -> ContainerLike { rerun::blueprint::TensorView::new(name(n)).with_origin(at(root, origin)).into() };
    ContainerLike::from(
        Vertical::new([
            ContainerLike::from(Horizontal::new([
                camera_history(name("camera history"), root),
                predicted_frame(name("predicted frame"), root),
                view("ground truth frame", "prediction/ground_truth"),
            ])),
            ContainerLike::from(
                Horizontal::new([
                    view("BEV (ego-centred, 64 m)", "bev_ego"),
                    ContainerLike::from(Tabs::new([
                        without("where the action query looks: the latest frame slot", "attention/slot_frame", "frame_pass"),
                        without("where the action query looks: context frame t", "camera/context", "image/frame_pass_attention"),
                        Spatial2DView::new(name("where the action query looks: current frame t"))
                            .with_origin(at(root, "camera/dynamic"))
                            .with_contents(["$origin/image/**"])
                            .into(),
                        without("where the predicted frame looks: the frame before it", "attention/slot_frame", "action_query"),
                        without("where the predicted frame looks: context frame t", "camera/context", "image/attention"),
                        tensor("action query attention (layer x head x key)", "attention/action_query/heads"),
                        tensor("frame pass attention (layer x key)", "attention/frame_pass/layers"),
                        view("attention mask: generated part", "attention/mask_detail"),
                        view("attention mask: whole sequence", "attention/mask"),
                        view("BEV: whole map", "bev"),
                        view("predicted frame: uncertainty (1 - top-1 probability per code)", "prediction/frame"),
                        view("predicted codes", "prediction/codes"),
                        Spatial2DView::new(name("depth"))
                            .with_origin(at(root, "camera/dynamic"))
                            .with_contents(["$origin/**", "- $origin/image/attention"])
                            .into(),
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

/// `compare`'s layout: the camera, each branch's predicted frame (titled by branch) and the
/// ground truth on top; one ego-centred BEV with every branch's waypoints and the ground truth
/// in distinct colours (legend at its top edge); the divergence plot and, in tabs, each
/// branch's attention-mask detail, plots and log.
fn compare_views(roots: &[String]) -> rerun::blueprint::ContainerLike {
    use rerun::blueprint::{ContainerLike, Horizontal, Spatial2DView, Tabs, TextLogView, TimeSeriesView, Vertical};
    let first = &roots[0];
    let mut top: Vec<ContainerLike> = vec![camera_history("camera history".into(), first)];
    top.extend(roots.iter().map(|r| predicted_frame(format!("{r}: predicted frame"), r)));
    top.push(Spatial2DView::new("ground truth frame").with_origin(at(first, "prediction/ground_truth")).into());
    let mut bev_contents: Vec<String> = ["map/**", "agents/**", "ego", "frame", "waypoints/ground_truth"]
        .iter()
        .map(|p| format!("/{}", at(first, &format!("bev_ego/{p}"))))
        .collect();
    bev_contents.extend(roots.iter().map(|r| format!("/{}", at(r, "bev_ego/waypoints/predicted"))));
    bev_contents.push("/compare/legend/**".into());
    let names = roots.join(" vs ");
    let mut tabs: Vec<ContainerLike> = Vec::new();
    for r in roots {
        tabs.push(
            TimeSeriesView::new(format!("{r}: waypoints and frames"))
                .with_origin(at(r, "metrics"))
                .with_contents(["$origin/**", "- $origin/pdm/**"])
                .into(),
        );
        tabs.push(TimeSeriesView::new(format!("{r}: PDM score")).with_origin(at(r, "metrics/pdm")).into());
        tabs.push(TextLogView::new(format!("{r}: log")).with_origin(at(r, "log")).into());
    }
    tabs.extend(
        roots
            .iter()
            .map(|r| Spatial2DView::new(format!("{r}: attention mask, generated part")).with_origin(at(r, "attention/mask_detail")).into()),
    );
    ContainerLike::from(
        Vertical::new([
            ContainerLike::from(Horizontal::new(top)),
            ContainerLike::from(
                Horizontal::new([
                    Spatial2DView::new(format!("BEV (ego-centred, 64 m): {names} vs ground truth"))
                        .with_origin("/")
                        .with_contents(bev_contents)
                        .into(),
                    ContainerLike::from(Vertical::new([
                        TimeSeriesView::new("divergence between branches")
                            .with_origin("compare")
                            .with_contents(["$origin/waypoint_distance", "$origin/codes_differ"])
                            .into(),
                        ContainerLike::from(Tabs::new(tabs)),
                    ])),
                ])
                .with_column_shares([0.45, 0.55]),
            ),
        ])
        .with_row_shares([0.32, 0.68]),
    )
}

/// The default layout: one branch's views, or the branches side by side with the divergence
/// plots below.
pub fn blueprint(roots: &[String]) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{Blueprint, TimePanel};
    // Open at the end of the rollout on sim_time: every waypoint and the last predicted frame
    // are on screen; scrub back from there.
    let time = TimePanel::new().with_timeline("sim_time").with_play_state(rerun::blueprint::components::PlayState::Following);
    let bp = match roots {
        [one] => Blueprint::new(branch_views(one)),
        many => Blueprint::new(compare_views(many)),
    };
    bp.with_time_panel(time)
}
