//! Non-maximum suppression on trajectory endpoints: ensembling the N × M hydra
//! trajectories down to M with renormalised probabilities.

/// Picks `m` candidates: greedily by descending probability, skipping any whose
/// endpoint lies within `threshold` metres of an already kept one; when fewer than
/// `m` survive, the most probable suppressed ones fill up. Returns the chosen
/// indices most probable first (fill-ups included: the output is always sorted by
/// descending probability, so mode w of two agents are their w-th most probable).
/// Ties keep the earlier index.
pub fn nms_select(
    endpoints: &[[f32; 2]],
    probabilities: &[f32],
    m: usize,
    threshold: f32,
) -> Vec<usize> {
    assert_eq!(
        endpoints.len(),
        probabilities.len(),
        "one endpoint per probability"
    );
    let mut order: Vec<usize> = (0..probabilities.len()).collect();
    order.sort_by(|&a, &b| {
        probabilities[b]
            .total_cmp(&probabilities[a])
            .then(a.cmp(&b))
    });
    let mut kept: Vec<usize> = Vec::with_capacity(m);
    let mut suppressed = Vec::new();
    let threshold2 = threshold * threshold;
    for &i in &order {
        if kept.len() == m {
            break;
        }
        let close = kept.iter().any(|&j| {
            let dx = endpoints[i][0] - endpoints[j][0];
            let dy = endpoints[i][1] - endpoints[j][1];
            dx * dx + dy * dy <= threshold2
        });
        if close {
            suppressed.push(i);
        } else {
            kept.push(i);
        }
    }
    for i in suppressed {
        if kept.len() == m {
            break;
        }
        kept.push(i);
    }
    kept.sort_by(|&a, &b| {
        probabilities[b]
            .total_cmp(&probabilities[a])
            .then(a.cmp(&b))
    });
    kept
}

/// The candidates one agent keeps and their renormalised probabilities, most
/// probable first.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    /// Indices into the C candidates.
    pub indices: Vec<usize>,
    /// Their probabilities, summing to 1.
    pub probabilities: Vec<f32>,
}

/// The post-processing of inference for one agent: `trajectories` holds C × H × 2
/// values (C candidates of H points), `probabilities` C. With `use_nms` (more than
/// one hydra head) [`nms_select`] on the endpoints, otherwise the `keep` most
/// probable (ties: the earlier index); the kept probabilities renormalised.
pub fn select_candidates(
    trajectories: &[f32],
    probabilities: &[f32],
    horizon: usize,
    keep: usize,
    use_nms: bool,
    nms_threshold: f32,
) -> Selection {
    let candidates = probabilities.len();
    assert_eq!(
        trajectories.len(),
        candidates * horizon * 2,
        "C × H × 2 trajectory values"
    );
    let indices = if use_nms {
        let endpoints: Vec<[f32; 2]> = (0..candidates)
            .map(|c| {
                let base = c * horizon * 2 + (horizon - 1) * 2;
                [trajectories[base], trajectories[base + 1]]
            })
            .collect();
        nms_select(&endpoints, probabilities, keep, nms_threshold)
    } else {
        let mut order: Vec<usize> = (0..candidates).collect();
        order.sort_by(|&x, &y| {
            probabilities[y]
                .total_cmp(&probabilities[x])
                .then(x.cmp(&y))
        });
        order.truncate(keep);
        order
    };
    let mut kept: Vec<f32> = indices.iter().map(|&c| probabilities[c]).collect();
    renormalize(&mut kept);
    Selection {
        indices,
        probabilities: kept,
    }
}

/// Scales probabilities to sum to 1 (uniform when they sum to 0).
pub fn renormalize(probabilities: &mut [f32]) {
    let total: f32 = probabilities.iter().sum();
    if total > 0.0 && total.is_finite() {
        probabilities.iter_mut().for_each(|p| *p /= total);
    } else {
        let uniform = 1.0 / probabilities.len().max(1) as f32;
        probabilities.iter_mut().for_each(|p| *p = uniform);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn duplicates_are_removed() {
        let endpoints = [[0.0, 0.0], [0.5, 0.0], [10.0, 0.0], [20.0, 0.0]];
        let probs = [0.4, 0.3, 0.2, 0.1];
        assert_eq!(nms_select(&endpoints, &probs, 3, 2.0), vec![0, 2, 3]);
    }

    #[test]
    fn fill_up_when_too_few_survive() {
        let endpoints = [[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.3, 0.0]];
        let probs = [0.1, 0.4, 0.3, 0.2];
        assert_eq!(nms_select(&endpoints, &probs, 3, 2.0), vec![1, 2, 3]);
    }

    #[test]
    fn fill_ups_keep_the_most_probable_first() {
        // 1 is suppressed by 0, 2 is far: kept [0, 2], filled up with 1. The output
        // used to read [0.40, 0.10, 0.35].
        let endpoints = [[0.0, 0.0], [0.5, 0.0], [30.0, 0.0]];
        let probs = [0.4, 0.35, 0.1];
        let chosen = nms_select(&endpoints, &probs, 3, 2.0);
        assert_eq!(chosen, vec![0, 1, 2]);
        let ordered: Vec<f32> = chosen.iter().map(|&i| probs[i]).collect();
        assert!(ordered.windows(2).all(|w| w[0] >= w[1]), "{ordered:?}");
    }

    #[test]
    fn renormalised() {
        let mut p = [0.2, 0.2, 0.1];
        renormalize(&mut p);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!((p[0] - 0.4).abs() < 1e-6);
        let mut zeros = [0.0, 0.0];
        renormalize(&mut zeros);
        assert_eq!(zeros, [0.5, 0.5]);
    }
}
