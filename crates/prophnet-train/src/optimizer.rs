//! Adam with its state exposed, so that checkpoints hold the moment estimates and
//! a resumed run continues exactly.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{backprop::GradStore, Device, Result, Tensor, Var};
use candle_nn::VarMap;

/// Adam (Kingma & Ba) without weight decay.
pub struct Adam {
    vars: Vec<(String, Var)>,
    first_moment: Vec<Tensor>,
    second_moment: Vec<Tensor>,
    pub step: usize,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

/// The variables of a var map with their names, sorted by name (a stable order for
/// per-variable state).
pub(crate) fn sorted_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?;
    let mut vars: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(vars)
}

impl Adam {
    pub fn new(varmap: &VarMap, beta1: f64, beta2: f64, eps: f64) -> Result<Self> {
        let vars = sorted_vars(varmap)?;
        let first_moment = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<Result<_>>()?;
        let second_moment = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<Result<_>>()?;
        Ok(Self {
            vars,
            first_moment,
            second_moment,
            step: 0,
            beta1,
            beta2,
            eps,
        })
    }

    /// The optimised variables with their names, sorted by name.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// Global L2 norm of the gradients. The per-variable sums stay on the device and
    /// are read back once (on a GPU, one synchronisation instead of one per variable).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let sums = self
            .vars
            .iter()
            .filter_map(|(_, var)| grads.get(var.as_tensor()))
            .map(|g| g.sqr()?.sum_all())
            .collect::<Result<Vec<_>>>()?;
        if sums.is_empty() {
            return Ok(0.0);
        }
        let total = Tensor::stack(&sums, 0)?
            .to_dtype(candle_core::DType::F64)?
            .sum_all()?
            .to_scalar::<f64>()?;
        Ok(total.sqrt())
    }

    /// One update with learning rate `lr`; gradients are scaled by `grad_scale`
    /// (for clipping).
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let correction1 = 1.0 - self.beta1.powi(t);
        let correction2 = 1.0 - self.beta2.powi(t);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(grad) = grads.get(var.as_tensor()) else {
                continue;
            };
            let (m, v) = prophnet_model::cpu::adam_update(
                var,
                grad,
                &self.first_moment[i],
                &self.second_moment[i],
                prophnet_model::cpu::AdamHyper {
                    beta1: self.beta1,
                    beta2: self.beta2,
                    eps: self.eps,
                    lr,
                    grad_scale,
                    correction1,
                    correction2,
                },
            )?;
            self.first_moment[i] = m;
            self.second_moment[i] = v;
        }
        Ok(())
    }

    /// The moment estimates as named tensors (`m.<var>`, `v.<var>`).
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{name}"), self.first_moment[i].clone());
            out.insert(format!("v.{name}"), self.second_moment[i].clone());
        }
        out
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.state_tensors(), path)
    }

    /// Restores the moments saved by [`Adam::save`]; `step` is restored separately.
    pub fn load(&mut self, path: &Path, device: &Device) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, device)?;
        for (i, (name, _)) in self.vars.iter().enumerate() {
            let (Some(m), Some(v)) = (
                tensors.get(&format!("m.{name}")),
                tensors.get(&format!("v.{name}")),
            ) else {
                candle_core::bail!("optimizer state lacks `{name}`")
            };
            self.first_moment[i] = m.clone();
            self.second_moment[i] = v.clone();
        }
        Ok(())
    }
}
