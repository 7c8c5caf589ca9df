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

/// Renders the scene around the first target (±60 m) to an SVG document.
pub fn render_scene(
    scenario: &Scenario,
    map: &ArgoverseMap,
    targets: &[PlotTarget<'_>],
    t0: usize,
    title: &str,
) -> String {
    let focus = targets
        .first()
        .and_then(|t| scenario.track(t.track_id))
        .or_else(|| scenario.focal_track())
        .and_then(|t| t.state_at(t0).or(t.states.last()))
        .map_or([0.0, 0.0], |s| s.position);
    let view = View {
        center: focus,
        half: 60.0,
        size: 900.0,
    };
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
    let _ = writeln!(
        svg,
        r##"<text x="800" y="895" font-size="11" fill="#777">view 120 m × 120 m</text></svg>"##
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
