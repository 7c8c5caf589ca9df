//! Exponential moving average of the weights (Polyak averaging): a smoothed copy of
//! every variable, updated after each step, swapped in for validation and `best/`.

use std::path::Path;

use candle_core::{Device, Result, Tensor, Var};
use candle_nn::VarMap;

/// The averaged weights of a var map.
pub struct WeightAverage {
    vars: Vec<(String, Var)>,
    /// One averaged tensor per var (same order); `None` until the first update, so
    /// that weights loaded after construction (`init_from`) start the average.
    average: Option<Vec<Tensor>>,
    decay: f64,
    updates: usize,
}

impl WeightAverage {
    pub fn new(varmap: &VarMap, decay: f64) -> Result<Self> {
        Ok(Self {
            vars: crate::optimizer::sorted_vars(varmap)?,
            average: None,
            decay,
            updates: 0,
        })
    }

    /// The decay of the next update: min(decay, (1 + n)/(10 + n)) after n updates, so
    /// that the first steps' random weights fade quickly.
    pub fn current_decay(&self) -> f64 {
        let n = self.updates as f64;
        self.decay.min((1.0 + n) / (10.0 + n))
    }

    /// Folds the current weights into the average (call after every optimizer step).
    pub fn update(&mut self) -> Result<()> {
        let d = self.current_decay();
        match &mut self.average {
            None => {
                self.average = Some(
                    self.vars
                        .iter()
                        .map(|(_, v)| v.as_tensor().copy())
                        .collect::<Result<_>>()?,
                );
            }
            Some(average) => {
                for ((_, var), avg) in self.vars.iter().zip(average.iter_mut()) {
                    *avg = (avg.affine(d, 0.0)? + var.as_tensor().affine(1.0 - d, 0.0)?)?;
                }
            }
        }
        self.updates += 1;
        Ok(())
    }

    /// Exchanges the live weights and the average (twice = back to the live weights).
    /// Nothing happens before the first update.
    pub fn swap(&mut self) -> Result<()> {
        let Some(average) = &mut self.average else {
            return Ok(());
        };
        for ((_, var), avg) in self.vars.iter().zip(average.iter_mut()) {
            let live = var.as_tensor().copy()?;
            var.set(avg)?;
            *avg = live;
        }
        Ok(())
    }

    /// Runs `f` with the averaged weights in the model, then puts the live ones back
    /// (also when `f` fails).
    pub fn with_average<T, E: From<candle_core::Error>>(
        &mut self,
        f: impl FnOnce() -> std::result::Result<T, E>,
    ) -> std::result::Result<T, E> {
        self.swap()?;
        let result = f();
        self.swap()?;
        result
    }

    /// Saves the average (`avg.<var>`) and the update count (`updates`).
    pub fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.state_tensors()?, path)
    }

    /// The average (`avg.<var>`) and the update count (`updates`) as named tensors.
    pub fn state_tensors(&self) -> Result<std::collections::HashMap<String, Tensor>> {
        let mut out = std::collections::HashMap::new();
        if let Some(average) = &self.average {
            for ((name, _), avg) in self.vars.iter().zip(average) {
                out.insert(format!("avg.{name}"), avg.clone());
            }
        }
        let device = self
            .vars
            .first()
            .map(|(_, v)| v.device().clone())
            .unwrap_or(Device::Cpu);
        out.insert(
            "updates".to_string(),
            Tensor::new(&[self.updates as u32], &device)?,
        );
        Ok(out)
    }

    /// Restores what [`WeightAverage::save`] wrote.
    pub fn load(&mut self, path: &Path, device: &Device) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, device)?;
        let Some(updates) = tensors.get("updates") else {
            candle_core::bail!("the weight average lacks `updates`")
        };
        self.updates = updates.to_vec1::<u32>()?[0] as usize;
        if self.updates == 0 {
            self.average = None;
            return Ok(());
        }
        let mut average = Vec::with_capacity(self.vars.len());
        for (name, _) in &self.vars {
            let Some(avg) = tensors.get(&format!("avg.{name}")) else {
                candle_core::bail!("the weight average lacks `{name}`")
            };
            average.push(avg.clone());
        }
        self.average = Some(average);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    fn one_var(value: f32) -> (VarMap, Var) {
        let varmap = VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let _ = vb
            .get_with_hints(2, "w", candle_nn::Init::Const(f64::from(value)))
            .unwrap();
        let var = varmap.data().lock().unwrap()["w"].clone();
        (varmap, var)
    }

    #[test]
    fn the_average_follows_the_weights_and_swaps_back_and_forth() {
        let (varmap, var) = one_var(1.0);
        let mut average = WeightAverage::new(&varmap, 0.5).unwrap();
        average.swap().unwrap(); // before any update: nothing to swap
        assert_eq!(var.as_tensor().to_vec1::<f32>().unwrap(), [1.0, 1.0]);
        average.update().unwrap(); // starts at the weights: 1
        var.set(&Tensor::new(&[3f32, 3.0], &Device::Cpu).unwrap())
            .unwrap();
        // Second update: decay min(0.5, 2/11) = 2/11 → 2/11·1 + 9/11·3.
        let d = average.current_decay();
        assert!((d - 2.0 / 11.0).abs() < 1e-12);
        average.update().unwrap();
        let expected = (d + (1.0 - d) * 3.0) as f32;
        let seen = average
            .with_average(|| var.as_tensor().to_vec1::<f32>())
            .unwrap();
        assert!((seen[0] - expected).abs() < 1e-6, "{seen:?} vs {expected}");
        assert_eq!(var.as_tensor().to_vec1::<f32>().unwrap(), [3.0, 3.0]);
        // Saved and loaded into a fresh average: the same numbers.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("avg.safetensors");
        average.save(&path).unwrap();
        let mut loaded = WeightAverage::new(&varmap, 0.5).unwrap();
        loaded.load(&path, &Device::Cpu).unwrap();
        assert_eq!(loaded.updates, 2);
        let again = loaded
            .with_average(|| var.as_tensor().to_vec1::<f32>())
            .unwrap();
        assert_eq!(again, seen);
    }
}
