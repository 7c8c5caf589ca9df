//! Plane geometry used by featurization: the agent-centric frame, polyline
//! resampling and the paper's segment features.

/// A rigid transform from the map frame to an agent-centric frame: origin at the
/// agent's position at t0, x+ along its heading at t0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentFrame {
    pub origin: [f64; 2],
    pub heading: f64,
    cos: f64,
    sin: f64,
}

impl AgentFrame {
    pub fn new(origin: [f64; 2], heading: f64) -> Self {
        Self {
            origin,
            heading,
            cos: heading.cos(),
            sin: heading.sin(),
        }
    }
    /// Map-frame point → agent frame.
    pub fn to_local(&self, point: [f64; 2]) -> [f64; 2] {
        let dx = point[0] - self.origin[0];
        let dy = point[1] - self.origin[1];
        [
            self.cos * dx + self.sin * dy,
            -self.sin * dx + self.cos * dy,
        ]
    }
    /// Map-frame vector (velocity) → agent frame.
    pub fn rotate_to_local(&self, vector: [f64; 2]) -> [f64; 2] {
        [
            self.cos * vector[0] + self.sin * vector[1],
            -self.sin * vector[0] + self.cos * vector[1],
        ]
    }
    /// Agent-frame point → map frame.
    pub fn to_map(&self, point: [f64; 2]) -> [f64; 2] {
        [
            self.origin[0] + self.cos * point[0] - self.sin * point[1],
            self.origin[1] + self.sin * point[0] + self.cos * point[1],
        ]
    }
}

/// Wraps an angle to (-π, π].
pub fn wrap_angle(angle: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut wrapped = (angle + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if wrapped <= -std::f64::consts::PI {
        wrapped += two_pi;
    }
    wrapped
}

/// Length of a polyline.
pub fn polyline_length(points: &[[f64; 2]]) -> f64 {
    points.windows(2).map(|w| distance(w[0], w[1])).sum::<f64>()
}

pub fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Resamples a polyline to `segments + 1` points equally spaced by arc length.
/// A polyline of one point (or zero length) repeats that point.
pub fn resample_polyline(points: &[[f64; 2]], segments: usize) -> Vec<[f64; 2]> {
    assert!(
        !points.is_empty(),
        "resample_polyline needs at least one point"
    );
    let total = polyline_length(points);
    if points.len() == 1 || total <= 1e-9 {
        return vec![points[0]; segments + 1];
    }
    let mut cumulative = Vec::with_capacity(points.len());
    cumulative.push(0.0);
    for w in points.windows(2) {
        let last = *cumulative.last().unwrap_or(&0.0);
        cumulative.push(last + distance(w[0], w[1]));
    }
    let mut out = Vec::with_capacity(segments + 1);
    let mut index = 0;
    for s in 0..=segments {
        let target = total * s as f64 / segments as f64;
        while index + 2 < points.len() && cumulative[index + 1] < target {
            index += 1;
        }
        let span = cumulative[index + 1] - cumulative[index];
        let fraction = if span > 1e-12 {
            ((target - cumulative[index]) / span).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let a = points[index];
        let b = points[index + 1];
        out.push([
            a[0] + fraction * (b[0] - a[0]),
            a[1] + fraction * (b[1] - a[1]),
        ]);
    }
    out
}

/// The closest point to the origin on segment (a, b).
pub fn closest_point_to_origin(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    if len2 <= 1e-18 {
        return a;
    }
    let t = (-(a[0] * ab[0] + a[1] * ab[1]) / len2).clamp(0.0, 1.0);
    [a[0] + t * ab[0], a[1] + t * ab[1]]
}

/// The paper's segment feature `[(a−b)/‖a−b‖, ‖c‖, c/‖c‖, ‖a−c‖, α]` with α the
/// heading of a→b, optionally followed by sin α, cos α. Degenerate segments (a = b)
/// give a zero direction; c = 0 gives a zero unit vector.
pub fn segment_features(a: [f64; 2], b: [f64; 2], with_sincos: bool, out: &mut Vec<f32>) {
    let d = [a[0] - b[0], a[1] - b[1]];
    let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
    let direction = if len > 1e-9 {
        [d[0] / len, d[1] / len]
    } else {
        [0.0, 0.0]
    };
    let c = closest_point_to_origin(a, b);
    let c_norm = (c[0] * c[0] + c[1] * c[1]).sqrt();
    let c_unit = if c_norm > 1e-9 {
        [c[0] / c_norm, c[1] / c_norm]
    } else {
        [0.0, 0.0]
    };
    let a_to_c = distance(a, c);
    let alpha = (b[1] - a[1]).atan2(b[0] - a[0]);
    out.extend_from_slice(&[
        direction[0] as f32,
        direction[1] as f32,
        c_norm as f32,
        c_unit[0] as f32,
        c_unit[1] as f32,
        a_to_c as f32,
        alpha as f32,
    ]);
    if with_sincos {
        out.push(alpha.sin() as f32);
        out.push(alpha.cos() as f32);
    }
}

/// Distance from the origin to the closest point of a polyline.
pub fn polyline_distance_to_origin(points: &[[f64; 2]]) -> f64 {
    if points.len() == 1 {
        return (points[0][0].powi(2) + points[0][1].powi(2)).sqrt();
    }
    points
        .windows(2)
        .map(|w| {
            let c = closest_point_to_origin(w[0], w[1]);
            (c[0] * c[0] + c[1] * c[1]).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Whether `point` lies inside the closed polygon `boundary` (even-odd rule; the
/// last point need not repeat the first).
pub fn point_in_polygon(point: [f64; 2], boundary: &[[f64; 2]]) -> bool {
    let mut inside = false;
    let n = boundary.len();
    for i in 0..n {
        let (a, b) = (boundary[i], boundary[(i + 1) % n]);
        if (a[1] > point[1]) != (b[1] > point[1]) {
            let x = a[0] + (point[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
            if point[0] < x {
                inside = !inside;
            }
        }
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_round_trip() {
        let frame = AgentFrame::new([10.0, -3.0], 0.7);
        let p = [12.5, 4.0];
        let back = frame.to_map(frame.to_local(p));
        assert!((back[0] - p[0]).abs() < 1e-12 && (back[1] - p[1]).abs() < 1e-12);
        // A point straight ahead along the heading lands on +x.
        let ahead = [10.0 + 0.7f64.cos() * 5.0, -3.0 + 0.7f64.sin() * 5.0];
        let local = frame.to_local(ahead);
        assert!((local[0] - 5.0).abs() < 1e-12 && local[1].abs() < 1e-12);
    }

    #[test]
    fn resample_equal_spacing() {
        // Length 4, corner at arc length 1: the points sit at arc lengths 0..=4,
        // each 1 apart along the line (the corner falls on a point here).
        let pts = [[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]];
        let out = resample_polyline(&pts, 4);
        assert_eq!(out.len(), 5);
        for w in out.windows(2) {
            assert!((distance(w[0], w[1]) - 1.0).abs() < 1e-9, "{out:?}");
        }
        let expected = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0], [1.0, 3.0]];
        for (a, b) in out.iter().zip(&expected) {
            assert!(distance(*a, *b) < 1e-12, "{out:?}");
        }
        // A corner inside a segment: equal spacing is along the line, not the chord.
        let pts = [[0.0, 0.0], [1.5, 0.0], [1.5, 2.5]];
        let out = resample_polyline(&pts, 4);
        let expected = [[0.0, 0.0], [1.0, 0.0], [1.5, 0.5], [1.5, 1.5], [1.5, 2.5]];
        for (a, b) in out.iter().zip(&expected) {
            assert!(distance(*a, *b) < 1e-12, "{out:?}");
        }
    }

    #[test]
    fn points_inside_polygons() {
        let square = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]];
        assert!(point_in_polygon([1.0, 2.0], &square));
        assert!(!point_in_polygon([5.0, 2.0], &square));
        assert!(!point_in_polygon([-0.1, 2.0], &square));
        // A U shape: the notch is outside.
        let u = [
            [0.0, 0.0],
            [3.0, 0.0],
            [3.0, 3.0],
            [2.0, 3.0],
            [2.0, 1.0],
            [1.0, 1.0],
            [1.0, 3.0],
            [0.0, 3.0],
        ];
        assert!(!point_in_polygon([1.5, 2.0], &u));
        assert!(point_in_polygon([0.5, 2.0], &u));
    }

    #[test]
    fn wrap() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }
}
