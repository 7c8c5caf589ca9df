//! Baselines that run through the same prediction path as ProphNet: constant
//! velocity, lane following (our design: follow aligned lane centerlines of the
//! sample's road graph at the current speed, up to M lane paths) and the Argoverse
//! nearest-neighbour baseline (futures of the k training histories nearest to the
//! agent's, map-free).

use prophnet_data::features::KIND_CENTERLINE;
use prophnet_data::AgentSample;

use crate::model::{AgentPrediction, STEP_SECONDS};

const DT: f32 = STEP_SECONDS as f32;

fn current_velocity(sample: &AgentSample) -> [f32; 2] {
    let t = sample.history_mask.len();
    let base = (t - 1) * 6;
    [sample.history[base + 2], sample.history[base + 3]]
}

/// One trajectory at the t0 velocity (agent frame), probability 1.
pub fn constant_velocity(sample: &AgentSample, horizon: usize) -> AgentPrediction {
    let [vx, vy] = current_velocity(sample);
    let trajectory = (1..=horizon)
        .map(|i| [vx * DT * i as f32, vy * DT * i as f32])
        .collect();
    AgentPrediction {
        trajectories: vec![trajectory],
        probabilities: vec![1.0],
    }
}

fn centerlines(sample: &AgentSample) -> Vec<Vec<[f32; 2]>> {
    let l = sample.num_polylines();
    if l == 0 {
        return vec![];
    }
    let width = sample.polyline_points.len() / l;
    (0..l)
        .filter(|&i| sample.polyline_kinds[i] == KIND_CENTERLINE)
        .map(|i| {
            sample.polyline_points[i * width..(i + 1) * width]
                .chunks(2)
                .map(|p| [p[0], p[1]])
                .collect()
        })
        .collect()
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Follows lane paths: start lanes pass within 3 m of the agent and point within
/// 45° of its heading; paths extend through lanes whose start touches the current
/// end (≤ 1.5 m). Each path is travelled at the t0 speed; paths are weighted by
/// how close their start lane is. Falls back to constant velocity.
pub fn lane_following(sample: &AgentSample, horizon: usize, max_modes: usize) -> AgentPrediction {
    let [vx, vy] = current_velocity(sample);
    let speed = (vx * vx + vy * vy).sqrt();
    let lanes = centerlines(sample);
    let mut starts: Vec<(f32, usize, usize)> = Vec::new();
    for (i, lane) in lanes.iter().enumerate() {
        for j in 0..lane.len() - 1 {
            let (a, b) = (lane[j], lane[j + 1]);
            let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
            let d = dist(a, [0.0, 0.0]).min(dist(b, [0.0, 0.0]));
            if d < 3.0 && heading.abs() < std::f32::consts::FRAC_PI_4 {
                starts.push((d, i, j));
                break;
            }
        }
    }
    if starts.is_empty() || speed < 0.5 {
        return constant_velocity(sample, horizon);
    }
    starts.sort_by(|a, b| a.0.total_cmp(&b.0));
    let needed = speed * DT * horizon as f32 + 1.0;
    let mut paths: Vec<(f32, Vec<[f32; 2]>)> = Vec::new();
    let mut stack: Vec<(f32, Vec<[f32; 2]>, usize, usize)> = starts
        .iter()
        .map(|&(d, i, j)| (d, lanes[i][j..].to_vec(), i, 0))
        .collect();
    while let Some((d, path, last, depth)) = stack.pop() {
        let length: f32 = path.windows(2).map(|w| dist(w[0], w[1])).sum();
        let end = *path.last().unwrap_or(&[0.0, 0.0]);
        let next: Vec<usize> = (0..lanes.len())
            .filter(|&k| k != last && dist(lanes[k][0], end) < 1.5)
            .collect();
        if length >= needed || next.is_empty() || depth > 6 || paths.len() + stack.len() > 64 {
            paths.push((d, path));
            continue;
        }
        for k in next {
            let mut extended = path.clone();
            extended.extend_from_slice(&lanes[k][1..]);
            stack.push((d, extended, k, depth + 1));
        }
    }
    paths.sort_by(|a, b| a.0.total_cmp(&b.0));
    paths.truncate(max_modes.max(1));
    let mut trajectories = Vec::with_capacity(paths.len());
    let mut weights = Vec::with_capacity(paths.len());
    for (d, path) in &paths {
        // Arc-length walk from the point on the path closest to the agent.
        let mut cumulative = vec![0f32];
        for w in path.windows(2) {
            cumulative.push(cumulative.last().copied().unwrap_or(0.0) + dist(w[0], w[1]));
        }
        let offset = (0..path.len())
            .min_by(|&a, &b| dist(path[a], [0.0, 0.0]).total_cmp(&dist(path[b], [0.0, 0.0])))
            .map_or(0.0, |i| cumulative[i]);
        let trajectory: Vec<[f32; 2]> = (1..=horizon)
            .map(|step| {
                let s = offset + speed * DT * step as f32;
                let i = cumulative
                    .partition_point(|c| *c < s)
                    .clamp(1, path.len() - 1);
                let span = (cumulative[i] - cumulative[i - 1]).max(1e-6);
                let t = ((s - cumulative[i - 1]) / span)
                    .clamp(0.0, if i == path.len() - 1 { f32::MAX } else { 1.0 });
                let (a, b) = (path[i - 1], path[i]);
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
            })
            .collect();
        trajectories.push(trajectory);
        weights.push(1.0 / (1.0 + d));
    }
    let total: f32 = weights.iter().sum();
    let probabilities = weights.iter().map(|w| w / total).collect();
    AgentPrediction {
        trajectories,
        probabilities,
    }
}

/// The Argoverse nearest-neighbour baseline (argoverse-api `nn_train.py`, map-free):
/// every training history is normalised (translated to its position at t0 and rotated
/// to its heading there: the agent frame of the samples), and an agent's forecast is
/// the futures of the `modes` training histories nearest to its own (mean L2 distance
/// over the steps both observe), nearest first. Probabilities fall with the rank,
/// p_i ∝ 1 / (i + 1) (the original baseline gives none), so k = 1 keeps the nearest.
#[derive(Debug, Clone)]
pub struct NearestNeighbors {
    /// Per training entry: T × 2 history positions.
    histories: Vec<Vec<[f32; 2]>>,
    /// Per training entry: H × 2 future positions.
    futures: Vec<Vec<[f32; 2]>>,
    modes: usize,
}

impl NearestNeighbors {
    /// An empty index for `modes` trajectories per forecast.
    pub fn new(modes: usize) -> Self {
        Self {
            histories: Vec::new(),
            futures: Vec::new(),
            modes: modes.max(1),
        }
    }

    /// Adds a training sample: only one whose history and future are observed at
    /// every step (a whole training trajectory); returns whether it was kept.
    pub fn add(&mut self, sample: &AgentSample) -> bool {
        let full = |mask: &[u8]| !mask.is_empty() && mask.iter().all(|&m| m == 1);
        if !full(&sample.history_mask) || !full(&sample.future_mask) {
            return false;
        }
        self.histories
            .push(sample.history.chunks(6).map(|s| [s[0], s[1]]).collect());
        self.futures
            .push(sample.future.chunks(2).map(|p| [p[0], p[1]]).collect());
        true
    }

    pub fn len(&self) -> usize {
        self.histories.len()
    }

    pub fn is_empty(&self) -> bool {
        self.histories.is_empty()
    }

    /// The forecast of one agent (agent frame); constant velocity when the index is
    /// empty or the sample's sizes differ from the training samples'.
    pub fn predict(&self, sample: &AgentSample, horizon: usize) -> AgentPrediction {
        let t = sample.history_mask.len();
        let usable =
            !self.is_empty() && self.histories[0].len() == t && self.futures[0].len() == horizon;
        if !usable {
            return constant_velocity(sample, horizon);
        }
        let query: Vec<Option<[f32; 2]>> = (0..t)
            .map(|s| {
                (sample.history_mask[s] == 1)
                    .then(|| [sample.history[s * 6], sample.history[s * 6 + 1]])
            })
            .collect();
        let mut nearest: Vec<(f32, usize)> = self
            .histories
            .iter()
            .enumerate()
            .map(|(i, history)| {
                let (sum, count) = query
                    .iter()
                    .zip(history)
                    .filter_map(|(q, h)| q.map(|q| dist(q, *h)))
                    .fold((0.0f32, 0usize), |(s, c), d| (s + d, c + 1));
                (sum / count.max(1) as f32, i)
            })
            .collect();
        let keep = self.modes.min(nearest.len());
        nearest.select_nth_unstable_by(keep - 1, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        nearest.truncate(keep);
        nearest.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let weights: Vec<f32> = (0..keep).map(|i| 1.0 / (i as f32 + 1.0)).collect();
        let total: f32 = weights.iter().sum();
        AgentPrediction {
            trajectories: nearest
                .iter()
                .map(|&(_, i)| self.futures[i].clone())
                .collect(),
            probabilities: weights.iter().map(|w| w / total).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prophnet_data::{ObjectCategory, ObjectType, SampleMeta};

    /// A map-free sample moving along x at `speed` m/s (T = 4, H = 3), with a full
    /// future that continues at `future_speed`.
    fn sample(speed: f32, future_speed: f32) -> AgentSample {
        let t = 4;
        let history: Vec<f32> = (0..t)
            .flat_map(|s| {
                let x = (s as f32 - 3.0) * speed * DT;
                [x, 0.0, speed, 0.0, 0.0, 1.0]
            })
            .collect();
        AgentSample {
            meta: SampleMeta {
                scenario_id: format!("{speed}"),
                track_id: "a".into(),
                object_type: ObjectType::Others,
                category: ObjectCategory::Focal,
                origin: [0.0, 0.0],
                heading: 0.0,
            },
            history,
            history_mask: vec![1; t],
            neighbors: vec![],
            neighbor_mask: vec![],
            neighbor_types: vec![],
            polylines: vec![],
            polyline_kinds: vec![],
            polyline_lane_types: vec![],
            polyline_marks: vec![],
            polyline_intersections: vec![],
            polyline_points: vec![],
            future: (1..=3)
                .flat_map(|s| [s as f32 * future_speed * DT, 0.0])
                .collect(),
            future_mask: vec![1; 3],
        }
    }

    #[test]
    fn nearest_neighbours_are_the_closest_histories_in_order() {
        let mut index = NearestNeighbors::new(2);
        for speed in [2.0, 10.0, 5.0] {
            assert!(index.add(&sample(speed, speed * 1.5)));
        }
        let mut partial = sample(3.0, 3.0);
        partial.future_mask[2] = 0;
        assert!(
            !index.add(&partial),
            "an incomplete future is not a training trajectory"
        );
        assert_eq!(index.len(), 3);
        // A 7 m/s history: nearest 5 m/s, then 10 m/s (2 m/s is farther at every step).
        let prediction = index.predict(&sample(7.0, 0.0), 3);
        assert_eq!(prediction.trajectories.len(), 2);
        assert!((prediction.trajectories[0][2][0] - 3.0 * 7.5 * DT).abs() < 1e-5);
        assert!((prediction.trajectories[1][2][0] - 3.0 * 15.0 * DT).abs() < 1e-5);
        assert!((prediction.probabilities[0] - 2.0 / 3.0).abs() < 1e-6);
        assert!((prediction.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        // An empty index falls back to constant velocity.
        let empty = NearestNeighbors::new(6).predict(&sample(6.0, 0.0), 3);
        assert_eq!(empty.trajectories.len(), 1);
    }
}
