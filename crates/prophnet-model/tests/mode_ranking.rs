//! The constant-velocity prior on the mode ranking (`mode_ranking`): what it does to
//! one prediction by hand, that `predict` applies it, and that configs carry it.

use candle_core::Device;
use candle_nn::VarMap;
use prophnet_data::synth::{generate_scene, SynthConfig};
use prophnet_data::{featurize_scenario, Batch, TargetSelection};
use prophnet_model::checkpoint::config_from_json;
use prophnet_model::config::ModeRanking;
use prophnet_model::model::t0_velocities;
use prophnet_model::{AgentPrediction, ModelConfig, ProphNet};

/// Two straight modes of 60 steps ending at `ends`.
fn prediction(ends: &[[f32; 2]], probabilities: &[f32]) -> AgentPrediction {
    AgentPrediction {
        trajectories: ends
            .iter()
            .map(|end| {
                (1..=60)
                    .map(|i| [end[0] * i as f32 / 60.0, end[1] * i as f32 / 60.0])
                    .collect()
            })
            .collect(),
        probabilities: probabilities.to_vec(),
    }
}

#[test]
fn the_prior_promotes_the_mode_near_constant_velocity() {
    // 10 m/s along x for 6 s: constant velocity ends at (60, 0). The classifier
    // prefers a stop at (20, 0); the other mode ends 1 m off constant velocity.
    let mut forecast = prediction(&[[20.0, 0.0], [59.0, 0.0]], &[0.7, 0.3]);
    let stop = forecast.trajectories[0].clone();
    let ranking = ModeRanking::ConstantVelocityPrior { sigma: 4.0 };
    let order = forecast.rank(ranking, [10.0, 0.0]);
    assert_eq!(order, vec![1, 0]);
    assert_eq!(forecast.trajectories[1], stop, "trajectories move whole");
    // p' ∝ p · exp(−d² / 2σ²): 0.3 · e^(−1/32) against 0.7 · e^(−1600/32).
    let expected = 0.3 * (-1.0f32 / 32.0).exp();
    let other = 0.7 * (-1600.0f32 / 32.0).exp();
    let want = expected / (expected + other);
    assert!((forecast.probabilities[0] - want).abs() < 1e-6);
    assert!((forecast.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    // A wide prior leaves the classifier's order.
    let mut wide = prediction(&[[20.0, 0.0], [59.0, 0.0]], &[0.7, 0.3]);
    let order = wide.rank(
        ModeRanking::ConstantVelocityPrior { sigma: 1000.0 },
        [10.0, 0.0],
    );
    assert_eq!(order, vec![0, 1]);
    assert!((wide.probabilities[0] - 0.7).abs() < 1e-3);
    // The classifier ranking changes nothing.
    let mut plain = prediction(&[[20.0, 0.0], [59.0, 0.0]], &[0.7, 0.3]);
    let before = plain.clone();
    assert_eq!(plain.rank(ModeRanking::Classifier, [10.0, 0.0]), vec![0, 1]);
    assert_eq!(plain, before);
}

#[test]
fn modes_far_from_constant_velocity_keep_an_order() {
    // exp(−d² / 2σ²) underflows for every mode here; the order must still follow
    // the distances and the probabilities stay finite.
    let mut forecast = prediction(
        &[[500.0, 0.0], [300.0, 0.0], [400.0, 0.0]],
        &[0.5, 0.2, 0.3],
    );
    let order = forecast.rank(
        ModeRanking::ConstantVelocityPrior { sigma: 1.0 },
        [0.0, 0.0],
    );
    assert_eq!(order, vec![1, 2, 0]);
    assert!(forecast.probabilities.iter().all(|p| p.is_finite()));
    assert!((forecast.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-6);
}

#[test]
fn predict_ranks_as_the_config_says() {
    let mut config = ModelConfig::tiny();
    config.features.include_scored_targets = true;
    let varmap = VarMap::new();
    let plain_model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
    let mut ranked_config = config.clone();
    ranked_config.mode_ranking = ModeRanking::ConstantVelocityPrior { sigma: 0.5 };
    let ranked_model = ProphNet::new_trainable(&ranked_config, &varmap, &Device::Cpu).unwrap();
    let scene = generate_scene(3, &SynthConfig::default());
    let mut scenario = scene.scenario;
    let (history, future) = (config.features.history_steps, config.features.future_steps);
    let offset = 50 - history;
    for track in &mut scenario.tracks {
        track
            .states
            .retain(|s| s.timestep >= offset && s.timestep < offset + history + future);
        track.states.iter_mut().for_each(|s| s.timestep -= offset);
    }
    let samples = featurize_scenario(
        &scenario,
        &scene.map,
        &TargetSelection::FocalAndScored,
        &config.features,
    )
    .unwrap();
    let batch = Batch::collate(&samples, &config.features, &Device::Cpu).unwrap();
    let plain = plain_model.predict(&batch).unwrap();
    let ranked = ranked_model.predict(&batch).unwrap();
    let velocities = t0_velocities(&batch).unwrap();
    assert_eq!(velocities.len(), plain.len());
    let mut reordered = 0;
    for ((plain, ranked), velocity) in plain.iter().zip(&ranked).zip(&velocities) {
        let mut by_hand = plain.clone();
        let order = by_hand.rank(ranked_config.mode_ranking, *velocity);
        assert_eq!(&by_hand, ranked);
        reordered += usize::from(order[0] != 0);
        let p = &ranked.probabilities;
        assert!(p.windows(2).all(|w| w[0] >= w[1]), "{p:?}");
    }
    assert!(
        reordered > 0,
        "a σ of 0.5 m should change some agent's top mode"
    );
}

#[test]
fn configs_carry_the_ranking_and_refuse_a_bad_sigma() {
    let path = std::path::Path::new("config.json");
    let mut value = serde_json::to_value(ModelConfig::small()).unwrap();
    assert_eq!(value["mode_ranking"], serde_json::json!("classifier"));
    value
        .as_object_mut()
        .unwrap()
        .remove("mode_ranking")
        .unwrap();
    let legacy = config_from_json(&value.to_string(), path).unwrap();
    assert_eq!(legacy.mode_ranking, ModeRanking::Classifier);
    value["mode_ranking"] = serde_json::json!({"constant_velocity_prior": {"sigma": 4.0}});
    let ranked = config_from_json(&value.to_string(), path).unwrap();
    assert_eq!(
        ranked.mode_ranking,
        ModeRanking::ConstantVelocityPrior { sigma: 4.0 }
    );
    for bad in [0.0, -1.0] {
        value["mode_ranking"] = serde_json::json!({"constant_velocity_prior": {"sigma": bad}});
        let err = config_from_json(&value.to_string(), path)
            .unwrap_err()
            .to_string();
        assert!(err.contains("sigma"), "{err}");
    }
}
