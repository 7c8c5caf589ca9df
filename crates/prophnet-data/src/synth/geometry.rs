//! Plane geometry of the procedural maps: vectors, lines, Hermite curves, offsets.

pub(super) fn add(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}

pub(super) fn scale(a: [f64; 2], k: f64) -> [f64; 2] {
    [a[0] * k, a[1] * k]
}

pub(super) fn unit(angle: f64) -> [f64; 2] {
    [angle.cos(), angle.sin()]
}

/// The right-hand normal of a direction.
pub(super) fn right_of(d: [f64; 2]) -> [f64; 2] {
    [d[1], -d[0]]
}

pub(super) fn line(a: [f64; 2], b: [f64; 2], spacing: f64) -> Vec<[f64; 2]> {
    let length = crate::geometry::distance(a, b);
    let n = ((length / spacing).ceil() as usize).max(1);
    (0..=n)
        .map(|i| {
            let t = i as f64 / n as f64;
            [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
        })
        .collect()
}

/// A cubic Hermite curve from `a` (direction `da`) to `b` (direction `db`).
pub(super) fn hermite(
    a: [f64; 2],
    da: [f64; 2],
    b: [f64; 2],
    db: [f64; 2],
    points: usize,
) -> Vec<[f64; 2]> {
    let chord = crate::geometry::distance(a, b);
    let (ta, tb) = (scale(da, chord), scale(db, chord));
    (0..=points)
        .map(|i| {
            let t = i as f64 / points as f64;
            let (t2, t3) = (t * t, t * t * t);
            let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
            let h10 = t3 - 2.0 * t2 + t;
            let h01 = -2.0 * t3 + 3.0 * t2;
            let h11 = t3 - t2;
            [
                h00 * a[0] + h10 * ta[0] + h01 * b[0] + h11 * tb[0],
                h00 * a[1] + h10 * ta[1] + h01 * b[1] + h11 * tb[1],
            ]
        })
        .collect()
}

/// Offsets a polyline sideways (positive = to the right of travel).
pub(super) fn offset_polyline(points: &[[f64; 2]], offset: f64) -> Vec<[f64; 2]> {
    (0..points.len())
        .map(|i| {
            let a = points[i.saturating_sub(1)];
            let b = points[(i + 1).min(points.len() - 1)];
            let d = [b[0] - a[0], b[1] - a[1]];
            let n = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-9);
            let r = right_of([d[0] / n, d[1] / n]);
            add(points[i], scale(r, offset))
        })
        .collect()
}

/// Distance from `p` to the segment a–b (the segment seen from `p`:
/// [`crate::geometry::closest_point_to_origin`]).
pub(super) fn distance_to_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let relative = |q: [f64; 2]| [q[0] - p[0], q[1] - p[1]];
    let c = crate::geometry::closest_point_to_origin(relative(a), relative(b));
    c[0].hypot(c[1])
}

/// The walking line of a crosswalk (between the middles of its two edges' ends).
pub(super) fn crossing_axis(c: &[[f64; 2]; 4]) -> ([f64; 2], [f64; 2]) {
    let mid = |p: [f64; 2], q: [f64; 2]| [(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0];
    (mid(c[0], c[2]), mid(c[1], c[3]))
}

pub(super) fn round2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}
