//! ProphNet (CVPR 2023, "Efficient Agent-Centric Motion Forecasting with
//! Anchor-Informed Proposals") in candle.
//!
//! Module map, in the paper's terms:
//! - [`gmlp`]: gMLP blocks with a masked spatial gating unit;
//! - [`encoder`]: G_hist, G_rela, G_road (and the MLP / 1-D CNN ablations);
//! - [`model`]: AcSR assembly and the whole network;
//! - [`proposals`]: orthogonally initialised queries + cross-attention → E_prop;
//! - [`anchors`]: self-attention over AcSR → E_anch and endpoints;
//! - [`aip`]: E_AiP = E_prop + E_anch;
//! - [`hydra`]: hydra prediction heads with fixed seeded subsets;
//! - [`nms`]: NMS ensembling down to M trajectories;
//! - [`ensemble`]: several models' forecasts clustered into M (weighted k-means);
//! - [`loss`]: hard-assigned NLL + mode CE + anchor smooth-L1.
//!
//! CPU speed: [`cpu`] holds every fast kernel (inference and training, with their
//! backward passes), one file per op. Each layer calls one dispatch function of
//! [`cpu`] per op (e.g. [`cpu::layer_norm`], [`cpu::gelu_gate`], [`cpu::attention`]),
//! handing it candle's composed ops as the reference; whether a kernel runs is
//! decided in one place, [`cpu::runs`].

pub mod aip;
pub mod anchors;
pub mod attention;
pub mod baselines;
pub mod checkpoint;
pub mod compare;
pub mod config;
pub mod cpu;
pub mod dense;
pub mod device;
pub mod encoder;
pub mod ensemble;
pub mod flops;
pub mod gmlp;
pub mod hydra;
pub mod init;
pub mod loss;
pub mod model;
pub mod nms;
pub mod norm;
pub mod proposals;

pub use checkpoint::{load_model, save_model, CheckpointError};
pub use config::ModelConfig;
pub use loss::{prophnet_loss, LossParts};
pub use model::{AgentPrediction, ModelOutput, ProphNet, StageTimes};
