//! SVG scene pictures: drivable area, lanes and crosswalks, every agent's history,
//! the target's history and true future, and the predicted trajectories with their
//! probabilities — the kind of figure in the paper.

use std::fmt::Write;

use prophnet_data::{ArgoverseMap, ObjectType, Scenario};

/// One target to draw: its id and predicted trajectories (map frame).
pub struct PlotTarget<'a> {
    pub track_id: &'a str,
    pub trajectories: &'a [Vec<[f64; 2]>],
    pub probabilities: &'a [f64],
}

struct View {
    center: [f64; 2],
    half: f64,
    size: f64,
}

impl View {
    fn px(&self, p: [f64; 2]) -> (f64, f64) {
        let s = self.size / (2.0 * self.half);
        (
            (p[0] - self.center[0] + self.half) * s,
            (self.center[1] + self.half - p[1]) * s,
        )
    }
    fn path(&self, points: &[[f64; 2]]) -> String {
        let mut d = String::new();
        for (i, p) in points.iter().enumerate() {
            let (x, y) = self.px(*p);
            let _ = write!(d, "{}{x:.1},{y:.1} ", if i == 0 { "M" } else { "L" });
        }
        d
    }
}

fn type_color(t: ObjectType) -> &'static str {
    match t {
        ObjectType::Vehicle | ObjectType::Bus => "#6c7a89",
        ObjectType::Pedestrian => "#8e44ad",
        ObjectType::Cyclist | ObjectType::Motorcyclist | ObjectType::RiderlessBicycle => "#16a085",
        _ => "#b0b0b0",
    }
}

const MODE_COLORS: [&str; 6] = [
    "#e74c3c", "#e67e22", "#f1c40f", "#d35400", "#c0392b", "#f39c12",
];

/// The smallest half-width of the view (m): 120 m × 120 m around a slow target.
const MIN_HALF_VIEW: f64 = 60.0;
/// Room left around what must be seen (m).
const VIEW_MARGIN: f64 = 8.0;

/// The square view that frames every target's history, true future and predicted
/// trajectories (at least [`MIN_HALF_VIEW`] each way, centred on them), falling
/// back to the focal track at t0.
fn frame(scenario: &Scenario, targets: &[PlotTarget<'_>], t0: usize) -> View {
    let mut seen: Vec<[f64; 2]> = Vec::new();
    for target in targets {
        if let Some(track) = scenario.track(target.track_id) {
            seen.extend(track.states.iter().map(|s| s.position));
        }
        seen.extend(target.trajectories.iter().flatten().copied());
    }
    seen.retain(|p| p[0].is_finite() && p[1].is_finite());
    if seen.is_empty() {
        let focus = scenario
            .focal_track()
            .and_then(|t| t.state_at(t0).or(t.states.last()))
            .map_or([0.0, 0.0], |s| s.position);
        seen.push(focus);
    }
    let (mut low, mut high) = (seen[0], seen[0]);
    for p in &seen {
        for axis in 0..2 {
            low[axis] = low[axis].min(p[axis]);
            high[axis] = high[axis].max(p[axis]);
        }
    }
    let half = ((high[0] - low[0]).max(high[1] - low[1]) / 2.0 + VIEW_MARGIN).max(MIN_HALF_VIEW);
    View {
        center: [(low[0] + high[0]) / 2.0, (low[1] + high[1]) / 2.0],
        half,
        size: 900.0,
    }
}

/// Renders the scene framing every target's history, true future and forecasts
/// (at least 120 m × 120 m) to an SVG document.
pub fn render_scene(
    scenario: &Scenario,
    map: &ArgoverseMap,
    targets: &[PlotTarget<'_>],
    t0: usize,
    title: &str,
) -> String {
    let view = frame(scenario, targets, t0);
    let mut svg = String::new();
    let _ = writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="900" height="960" viewBox="0 0 900 960" font-family="sans-serif">"#
    );
    let _ = writeln!(
        svg,
        r##"<rect width="900" height="960" fill="#ffffff"/><g>"##
    );
    for area in map.drivable_areas.values() {
        let pts: Vec<[f64; 2]> = area.area_boundary.iter().map(|p| p.xy()).collect();
        let _ = writeln!(
            svg,
            r##"<path d="{}Z" fill="#eceff1" stroke="none"/>"##,
            view.path(&pts)
        );
    }
    for crossing in map.pedestrian_crossings.values() {
        if let (Some(a), Some(b)) = (
            crossing.edge1.first().zip(crossing.edge1.last()),
            crossing.edge2.first().zip(crossing.edge2.last()),
        ) {
            let pts = [a.0.xy(), a.1.xy(), b.1.xy(), b.0.xy()];
            let _ = writeln!(
                svg,
                r##"<path d="{}Z" fill="#fff3c4" stroke="#e0c060" stroke-width="1"/>"##,
                view.path(&pts)
            );
        }
    }
    for lane in map.lane_segments.values() {
        for (boundary, mark) in [
            (&lane.left_lane_boundary, &lane.left_lane_mark_type),
            (&lane.right_lane_boundary, &lane.right_lane_mark_type),
        ] {
            let pts: Vec<[f64; 2]> = boundary.iter().map(|p| p.xy()).collect();
            let color = if mark.contains("YELLOW") {
                "#d4ac0d"
            } else if mark == "NONE" {
                "#d5d8dc"
            } else {
                "#95a5a6"
            };
            let dash = if mark.contains("DASH") {
                r#" stroke-dasharray="6,5""#
            } else {
                ""
            };
            let _ = writeln!(
                svg,
                r#"<path d="{}" fill="none" stroke="{color}" stroke-width="1.2"{dash}/>"#,
                view.path(&pts)
            );
        }
        let pts: Vec<[f64; 2]> = lane.centerline.iter().map(|p| p.xy()).collect();
        let _ = writeln!(
            svg,
            r##"<path d="{}" fill="none" stroke="#c8d6e5" stroke-width="0.8" stroke-dasharray="2,4"/>"##,
            view.path(&pts)
        );
    }
    let target_ids: Vec<&str> = targets.iter().map(|t| t.track_id).collect();
    for track in &scenario.tracks {
        let history = positions(track, |t| t <= t0);
        let Some(last) = history.last().copied() else {
            continue;
        };
        if target_ids.contains(&track.track_id.as_str()) {
            continue;
        }
        let color = type_color(track.object_type);
        let _ = writeln!(
            svg,
            r#"<path d="{}" fill="none" stroke="{color}" stroke-width="1.5" opacity="0.8"/>"#,
            view.path(&history)
        );
        let (x, y) = view.px(last);
        let _ = writeln!(
            svg,
            r#"<circle cx="{x:.1}" cy="{y:.1}" r="3" fill="{color}"/>"#
        );
    }
    for target in targets {
        let Some(track) = scenario.track(target.track_id) else {
            continue;
        };
        for (m, (trajectory, p)) in target
            .trajectories
            .iter()
            .zip(target.probabilities)
            .enumerate()
        {
            let color = MODE_COLORS[m % MODE_COLORS.len()];
            let start = track.state_at(t0).map_or(trajectory[0], |s| s.position);
            let mut pts = vec![start];
            pts.extend_from_slice(trajectory);
            let width = 1.5 + 3.0 * p;
            let _ = writeln!(
                svg,
                r#"<path d="{}" fill="none" stroke="{color}" stroke-width="{width:.1}" opacity="0.85"/>"#,
                view.path(&pts)
            );
            if let Some(end) = trajectory.last() {
                let (x, y) = view.px(*end);
                let _ = writeln!(
                    svg,
                    r##"<circle cx="{x:.1}" cy="{y:.1}" r="4" fill="{color}"/><text x="{:.1}" y="{:.1}" font-size="13" fill="#222">{p:.2}</text>"##,
                    x + 6.0,
                    y - 4.0
                );
            }
        }
        let history = positions(track, |t| t <= t0);
        let future = positions(track, |t| t >= t0);
        if future.len() > 1 {
            let _ = writeln!(
                svg,
                r##"<path d="{}" fill="none" stroke="#27ae60" stroke-width="3" stroke-dasharray="7,4"/>"##,
                view.path(&future)
            );
        }
        let _ = writeln!(
            svg,
            r##"<path d="{}" fill="none" stroke="#2e86de" stroke-width="3.5"/>"##,
            view.path(&history)
        );
        if let Some(now) = history.last() {
            let (x, y) = view.px(*now);
            let _ = writeln!(
                svg,
                r##"<circle cx="{x:.1}" cy="{y:.1}" r="6" fill="#2e86de" stroke="#fff" stroke-width="2"/>"##
            );
        }
    }
    let _ = writeln!(svg, "</g>");
    // History length at 10 Hz: 5 s in AV2 (t0 = 49), 2 s in AV1 (t0 = 19).
    let others = format!("other agents ({} s history)", (t0 + 1) as f64 / 10.0);
    let legend = [
        ("#2e86de", "target history"),
        ("#27ae60", "true future"),
        ("#e74c3c", "predictions (width ∝ probability)"),
        ("#6c7a89", others.as_str()),
    ];
    let _ = writeln!(
        svg,
        r##"<rect x="0" y="900" width="900" height="60" fill="#fafafa"/><text x="12" y="922" font-size="15" fill="#111">{}</text>"##,
        escape(title)
    );
    for (i, (color, label)) in legend.iter().enumerate() {
        let x = 12.0 + i as f64 * 220.0;
        let _ = writeln!(
            svg,
            r##"<rect x="{x}" y="936" width="18" height="6" fill="{color}"/><text x="{:.0}" y="944" font-size="12" fill="#333">{label}</text>"##,
            x + 24.0
        );
    }
    let side = 2.0 * view.half;
    let _ = writeln!(
        svg,
        r##"<text x="888" y="895" font-size="11" fill="#777" text-anchor="end">view {side:.0} m × {side:.0} m</text></svg>"##
    );
    svg
}

/// Map-frame positions of a track at the timesteps `keep` accepts.
fn positions(track: &prophnet_data::Track, keep: impl Fn(usize) -> bool) -> Vec<[f64; 2]> {
    track
        .states
        .iter()
        .filter(|s| keep(s.timestep))
        .map(|s| s.position)
        .collect()
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use prophnet_data::{ObjectCategory, Track, TrackState};

    /// A target at 25 m/s along +x (110 steps): history, future and forecasts span
    /// far more than 120 m.
    fn fast_scene() -> (Scenario, Vec<Vec<[f64; 2]>>) {
        let states = (0..110)
            .map(|t| TrackState {
                timestep: t,
                observed: t < 50,
                position: [1000.0 + 2.5 * t as f64, 500.0],
                heading: 0.0,
                velocity: [25.0, 0.0],
            })
            .collect();
        let scenario = Scenario {
            scenario_id: "fast".into(),
            city: None,
            focal_track_id: "7".into(),
            map_id: None,
            slice_id: None,
            start_timestamp: None,
            end_timestamp: None,
            num_timestamps: Some(110),
            warnings: Vec::new(),
            tracks: vec![Track {
                track_id: "7".into(),
                object_type: ObjectType::Vehicle,
                category: ObjectCategory::Focal,
                states,
            }],
        };
        // Six modes: straight on faster, and turning off 90 m to either side.
        let forecasts = (0..6)
            .map(|m| {
                (1..=60)
                    .map(|t| {
                        let x = 1000.0 + 2.5 * 49.0 + 3.0 * t as f64;
                        let side = (m as f64 - 2.5) * 0.6 * t as f64;
                        [x, 500.0 + side]
                    })
                    .collect()
            })
            .collect();
        (scenario, forecasts)
    }

    #[test]
    fn the_view_frames_history_every_mode_and_the_truth() {
        let (scenario, forecasts) = fast_scene();
        let probabilities = [0.3, 0.2, 0.2, 0.1, 0.1, 0.1];
        let targets = [PlotTarget {
            track_id: "7",
            trajectories: &forecasts,
            probabilities: &probabilities,
        }];
        let view = frame(&scenario, &targets, 49);
        let inside = |p: [f64; 2]| {
            let (x, y) = view.px(p);
            (0.0..=900.0).contains(&x) && (0.0..=900.0).contains(&y)
        };
        for state in &scenario.tracks[0].states {
            assert!(
                inside(state.position),
                "track point {:?} off the picture",
                state.position
            );
        }
        for point in forecasts.iter().flatten() {
            assert!(inside(*point), "forecast point {point:?} off the picture");
        }
        // The old fixed view (±60 m around t0) cut both the history and the forecasts.
        assert!(view.half > 60.0, "half-width {}", view.half);
        let svg = render_scene(&scenario, &ArgoverseMap::default(), &targets, 49, "fast");
        let side = format!("view {:.0} m × {:.0} m", 2.0 * view.half, 2.0 * view.half);
        assert!(svg.contains(&side), "the label states the real view");
        assert!(
            svg.contains(r#"text-anchor="end""#),
            "the label ends inside the picture"
        );
        // A slow target keeps the 120 m view.
        let slow = [PlotTarget {
            track_id: "7",
            trajectories: &[],
            probabilities: &[],
        }];
        let mut still = scenario.clone();
        for state in &mut still.tracks[0].states {
            state.position = [1000.0 + 0.1 * state.timestep as f64, 500.0];
        }
        assert_eq!(frame(&still, &slow, 49).half, MIN_HALF_VIEW);
    }
}
