//! Data-parallel training: one replica (process) per GPU, each running the same
//! model on its share of every global batch; after the backward pass the gradients
//! are summed across replicas, weighted by each replica's share of the samples, so
//! that every replica applies the gradient of the whole global batch — the update
//! one device would make with the replicas' batches concatenated (the loss is a
//! per-sample mean). Rank 0 validates, logs and writes checkpoints.
//!
//! The communication is a [`Collective`]: NCCL through cudarc on GPUs
//! ([`nccl::NcclCollective`], `cuda` feature), or [`ThreadGroup`], threads of one
//! process on the CPU (tests, and a reference the NCCL path is held to).

use std::sync::{Arc, Condvar, Mutex};

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Result, Tensor, Var};

/// The collective operations a replica needs: an element-wise sum over all ranks.
pub trait Collective {
    /// This replica's rank, 0-based; rank 0 leads (validation, logs, checkpoints).
    fn rank(&self) -> usize;
    /// The number of replicas.
    fn world_size(&self) -> usize;
    /// The element-wise sum over all ranks of `values`, a 1-D f32 tensor of the same
    /// length on every rank (on this replica's device). Every rank must call it.
    fn all_reduce_sum(&self, values: &Tensor) -> Result<Tensor>;
}

/// The samples of a global batch of `global` samples that `rank` of `world` trains
/// on: consecutive, as even as possible (the first `global % world` ranks one more).
pub fn shard_range(global: usize, rank: usize, world: usize) -> std::ops::Range<usize> {
    let base = global / world;
    let extra = global % world;
    let start = rank * base + rank.min(extra);
    let len = base + usize::from(rank < extra);
    start..start + len
}

/// Replaces every gradient in `grads` (for `vars`, in their order) by the weighted
/// sum over ranks of `weight` × the local gradient — with `weight` = this rank's
/// share of the global batch, the gradient of the global batch's mean loss. A
/// variable without a local gradient contributes zeros. `extras` (loss values, for
/// logging) are reduced the same way in the same call: their weighted sums (the
/// global batch's means) are returned, with the plain sum of `check` over ranks.
pub fn all_reduce_gradients(
    collective: &dyn Collective,
    vars: &[(String, Var)],
    grads: &mut GradStore,
    weight: f64,
    extras: &[f32],
    check: f32,
) -> Result<(Vec<f32>, f32)> {
    let Some((_, first)) = vars.first() else {
        candle_core::bail!("no parameters to synchronise");
    };
    let device = first.device().clone();
    let mut parts = Vec::with_capacity(vars.len() + 1);
    for (_, var) in vars {
        let part = match grads.get(var.as_tensor()) {
            Some(grad) => grad.flatten_all()?,
            None => Tensor::zeros(var.elem_count(), DType::F32, &device)?,
        };
        parts.push(part);
    }
    parts.push(Tensor::new(extras, &device)?);
    let weighted = (Tensor::cat(&parts, 0)? * weight)?;
    let flat = Tensor::cat(&[weighted, Tensor::new(&[check], &device)?], 0)?;
    let summed = collective.all_reduce_sum(&flat)?;
    let mut offset = 0;
    for (_, var) in vars {
        let n = var.elem_count();
        let grad = summed.narrow(0, offset, n)?.reshape(var.shape())?;
        grads.insert(var.as_tensor(), grad);
        offset += n;
    }
    let tail = summed
        .narrow(0, offset, extras.len() + 1)?
        .to_device(&Device::Cpu)?
        .to_vec1::<f32>()?;
    let (values, check) = tail.split_at(extras.len());
    Ok((values.to_vec(), check[0]))
}

/// Makes every rank's parameters rank 0's (the other ranks contribute zeros to a
/// sum), so replicas start identical whatever each one loaded.
pub fn broadcast_parameters(collective: &dyn Collective, vars: &[(String, Var)]) -> Result<()> {
    if vars.is_empty() {
        return Ok(());
    }
    let leader = collective.rank() == 0;
    let parts = vars
        .iter()
        .map(|(_, var)| {
            let flat = var.as_tensor().flatten_all()?;
            if leader {
                Ok(flat)
            } else {
                flat.zeros_like()
            }
        })
        .collect::<Result<Vec<_>>>()?;
    let summed = collective.all_reduce_sum(&Tensor::cat(&parts, 0)?)?;
    let mut offset = 0;
    for (_, var) in vars {
        let n = var.elem_count();
        var.set(&summed.narrow(0, offset, n)?.reshape(var.shape())?)?;
        offset += n;
    }
    Ok(())
}

/// Whether any rank passes `flag` (every rank must call it): how replicas agree to
/// stop when only rank 0 watches the clock.
pub fn any_rank(collective: &dyn Collective, flag: bool, device: &Device) -> Result<bool> {
    let value = Tensor::new(&[f32::from(u8::from(flag))], device)?;
    let summed = collective.all_reduce_sum(&value)?;
    Ok(summed.to_device(&Device::Cpu)?.to_vec1::<f32>()?[0] > 0.0)
}

/// A group of replicas that are threads of one process, reducing through shared
/// memory on the CPU: what the NCCL path is tested against without a GPU. A rank
/// that leaves the group — it returned, failed or panicked — makes every rank
/// waiting in (or later entering) a collective fail with an error naming it, instead
/// of waiting forever.
pub struct ThreadGroup {
    world_size: usize,
    state: Mutex<GroupState>,
    arrived_all: Condvar,
}

#[derive(Default)]
struct GroupState {
    /// Ranks at the current barrier.
    arrived: usize,
    /// Barriers passed (a waiter leaves when this moves on).
    generation: u64,
    /// The sum being formed, then read.
    sum: Option<Vec<f32>>,
    /// Why the group is broken: a rank left it.
    broken: Option<String>,
}

/// One thread's handle on a [`ThreadGroup`].
pub struct ThreadRank {
    rank: usize,
    group: Arc<ThreadGroup>,
}

impl ThreadGroup {
    /// Handles for ranks 0..world_size, one per thread.
    pub fn ranks(world_size: usize) -> Vec<ThreadRank> {
        let group = Arc::new(ThreadGroup {
            world_size,
            state: Mutex::new(GroupState::default()),
            arrived_all: Condvar::new(),
        });
        (0..world_size)
            .map(|rank| ThreadRank {
                rank,
                group: group.clone(),
            })
            .collect()
    }
}

impl ThreadRank {
    fn lock(&self) -> Result<std::sync::MutexGuard<'_, GroupState>> {
        self.group
            .state
            .lock()
            .map_err(|_| candle_core::Error::Msg("thread group lock poisoned".into()))
    }

    /// Waits until every rank reached this barrier; fails when a rank left.
    fn barrier(&self) -> Result<()> {
        let mut state = self.lock()?;
        if let Some(why) = &state.broken {
            candle_core::bail!("rank {}: {why}", self.rank);
        }
        let generation = state.generation;
        state.arrived += 1;
        if state.arrived == self.group.world_size {
            state.arrived = 0;
            state.generation += 1;
            self.group.arrived_all.notify_all();
            return Ok(());
        }
        loop {
            state = self
                .group
                .arrived_all
                .wait(state)
                .map_err(|_| candle_core::Error::Msg("thread group lock poisoned".into()))?;
            if state.generation != generation {
                return Ok(());
            }
            if let Some(why) = &state.broken {
                candle_core::bail!("rank {}: {why}", self.rank);
            }
        }
    }
}

impl Drop for ThreadRank {
    /// Leaving the group (at the end, after an error, in a panic) breaks it for the
    /// others: a rank still waiting for this one would wait forever.
    fn drop(&mut self) {
        let how = if std::thread::panicking() {
            "panicked"
        } else {
            "left the group"
        };
        if let Ok(mut state) = self.group.state.lock() {
            state.broken.get_or_insert_with(|| {
                format!("rank {} {how} while the others still needed it", self.rank)
            });
            self.group.arrived_all.notify_all();
        }
    }
}

impl Collective for ThreadRank {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.group.world_size
    }

    fn all_reduce_sum(&self, values: &Tensor) -> Result<Tensor> {
        let local = values.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        // Phase 1: every rank adds its values; phase 2: every rank reads the sum;
        // phase 3: the sum is cleared for the next call.
        {
            let mut state = self.lock()?;
            match state.sum.as_mut() {
                None => state.sum = Some(local.clone()),
                Some(total) if total.len() == local.len() => {
                    total.iter_mut().zip(&local).for_each(|(t, x)| *t += x);
                }
                Some(total) => candle_core::bail!(
                    "rank {} reduces {} values, another rank {}",
                    self.rank,
                    local.len(),
                    total.len()
                ),
            }
        }
        self.barrier()?;
        let total = self.lock()?.sum.clone().unwrap_or_default();
        self.barrier()?;
        if self.rank == 0 {
            self.lock()?.sum = None;
        }
        self.barrier()?;
        Tensor::from_vec(total, local.len(), values.device())
    }
}

/// Waits for the per-GPU processes of a `--gpus` run. When one fails, the others are
/// stopped (they would wait for it forever inside NCCL); when one has exited and
/// another is still running `exit_timeout` later (stuck in a collective nobody else
/// will join), every rank still running is stopped. Returns why, naming the rank.
pub fn supervise_ranks(
    children: &mut [std::process::Child],
    exit_timeout: std::time::Duration,
) -> std::result::Result<(), String> {
    let mut failure = None;
    let mut running: Vec<usize> = (0..children.len()).collect();
    let mut first_exit: Option<(usize, std::time::Instant)> = None;
    while !running.is_empty() && failure.is_none() {
        std::thread::sleep(std::time::Duration::from_millis(100));
        let mut still = Vec::with_capacity(running.len());
        for rank in running {
            match children[rank].try_wait() {
                Ok(Some(status)) if status.success() => {
                    first_exit.get_or_insert((rank, std::time::Instant::now()));
                }
                Ok(Some(status)) => failure = Some(format!("rank {rank} failed ({status})")),
                Ok(None) => still.push(rank),
                Err(error) => failure = Some(format!("rank {rank}: {error}")),
            }
        }
        running = still;
        if let (None, Some((done, since)), Some(&stuck)) = (&failure, first_exit, running.first()) {
            if since.elapsed() >= exit_timeout {
                failure = Some(format!(
                    "rank {stuck} had not exited {} s after rank {done} did (stuck in a collective?)",
                    exit_timeout.as_secs_f64()
                ));
            }
        }
    }
    if failure.is_some() {
        for child in children.iter_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
    failure.map_or(Ok(()), Err)
}

/// NCCL through cudarc: one process per GPU.
#[cfg(feature = "cuda")]
pub mod nccl {
    use std::path::Path;
    use std::time::{Duration, Instant};

    use candle_core::cuda_backend::cudarc::nccl::safe::{Comm, Id, ReduceOp};
    use candle_core::cuda_backend::CudaStorage;
    use candle_core::{CpuStorage, CustomOp1, Device, Layout, Result, Shape, Tensor};

    use super::Collective;

    /// This process's place in an NCCL group.
    pub struct NcclCollective {
        comm: Comm,
    }

    /// How long ranks other than 0 wait for rank 0's NCCL id file.
    const ID_WAIT: Duration = Duration::from_secs(300);

    impl NcclCollective {
        /// Joins the group of `world_size` ranks on `device` (a CUDA device). Rank 0
        /// creates the group's id and writes it to `id_file` (atomically); the others
        /// wait for that file. Returns once every rank has joined.
        pub fn join(
            device: &Device,
            rank: usize,
            world_size: usize,
            id_file: &Path,
        ) -> Result<Self> {
            let cuda = device.as_cuda_device()?;
            let id = if rank == 0 {
                let id = prophnet_model::device::catch_library_panic(|| {
                    Id::new().map_err(|e| candle_core::Error::Msg(format!("NCCL: {e:?}")))
                })?;
                let bytes: Vec<u8> = id.internal().iter().map(|&c| c as u8).collect();
                prophnet_data::atomic::write_atomic(id_file, &bytes)
                    .map_err(|e| candle_core::Error::Msg(format!("{}: {e}", id_file.display())))?;
                id
            } else {
                let start = Instant::now();
                loop {
                    match std::fs::read(id_file) {
                        Ok(bytes) if bytes.len() == 128 => {
                            let mut internal = [0 as std::ffi::c_char; 128];
                            for (slot, byte) in internal.iter_mut().zip(&bytes) {
                                *slot = *byte as std::ffi::c_char;
                            }
                            break Id::uninit(internal);
                        }
                        _ if start.elapsed() > ID_WAIT => candle_core::bail!(
                            "{}: rank {rank} waited {} s for rank 0's NCCL id",
                            id_file.display(),
                            ID_WAIT.as_secs()
                        ),
                        _ => std::thread::sleep(Duration::from_millis(50)),
                    }
                }
            };
            let comm = prophnet_model::device::catch_library_panic(|| {
                Comm::from_rank(cuda.cuda_stream(), rank, world_size, id)
                    .map_err(|e| candle_core::Error::Msg(format!("NCCL init (rank {rank}): {e:?}")))
            })?;
            Ok(Self { comm })
        }
    }

    impl Collective for NcclCollective {
        fn rank(&self) -> usize {
            self.comm.rank()
        }

        fn world_size(&self) -> usize {
            self.comm.world_size()
        }

        fn all_reduce_sum(&self, values: &Tensor) -> Result<Tensor> {
            values
                .contiguous()?
                .apply_op1_no_bwd(&AllReduceSum { comm: &self.comm })
        }
    }

    /// ncclAllReduce (sum) of an f32 tensor into a fresh buffer, on the stream
    /// candle's kernels run on (so it is ordered after the backward pass).
    struct AllReduceSum<'a> {
        comm: &'a Comm,
    }

    impl CustomOp1 for AllReduceSum<'_> {
        fn name(&self) -> &'static str {
            "nccl-all-reduce-sum"
        }

        fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
            candle_core::bail!("the NCCL all-reduce needs a CUDA tensor")
        }

        fn cuda_fwd(&self, storage: &CudaStorage, layout: &Layout) -> Result<(CudaStorage, Shape)> {
            let Some((start, end)) = layout.contiguous_offsets() else {
                candle_core::bail!("the NCCL all-reduce needs a contiguous tensor")
            };
            let input = storage.as_cuda_slice::<f32>()?.slice(start..end);
            let mut output = storage.device.alloc_zeros::<f32>(end - start)?;
            self.comm
                .all_reduce(&input, &mut output, &ReduceOp::Sum)
                .map_err(|e| candle_core::Error::Msg(format!("NCCL all-reduce: {e:?}")))?;
            Ok((
                CudaStorage::wrap_cuda_slice(output, storage.device.clone()),
                layout.shape().clone(),
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_the_batch_evenly() {
        for (global, world) in [(64, 4), (10, 3), (2, 4), (7, 1)] {
            let ranges: Vec<_> = (0..world).map(|r| shard_range(global, r, world)).collect();
            assert_eq!(ranges[0].start, 0);
            assert_eq!(ranges[world - 1].end, global);
            for pair in ranges.windows(2) {
                assert_eq!(pair[0].end, pair[1].start);
                assert!(pair[0].len() >= pair[1].len() && pair[0].len() - pair[1].len() <= 1);
            }
        }
    }

    #[test]
    fn a_thread_group_sums_across_ranks_repeatedly() {
        let ranks = ThreadGroup::ranks(3);
        let sums: Vec<Vec<Vec<f32>>> = std::thread::scope(|scope| {
            let handles: Vec<_> = ranks
                .iter()
                .map(|rank| {
                    scope.spawn(move || {
                        (0..4)
                            .map(|call| {
                                let r = rank.rank() as f32;
                                let values =
                                    Tensor::new(&[r, 10.0 * r + call as f32], &Device::Cpu)
                                        .unwrap();
                                rank.all_reduce_sum(&values)
                                    .unwrap()
                                    .to_vec1::<f32>()
                                    .unwrap()
                            })
                            .collect()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for rank_sums in &sums {
            for (call, sum) in rank_sums.iter().enumerate() {
                assert_eq!(sum, &vec![3.0, 30.0 + 3.0 * call as f32]);
            }
        }
    }

    #[test]
    fn a_rank_still_running_after_another_exited_is_stopped_and_named() {
        use std::process::Command;
        use std::time::{Duration, Instant};
        let spawn = |script: &str| Command::new("sh").args(["-c", script]).spawn().unwrap();
        let started = Instant::now();
        let mut stuck = vec![spawn("exit 0"), spawn("sleep 30")];
        let error = supervise_ranks(&mut stuck, Duration::from_millis(500)).unwrap_err();
        assert!(error.contains("rank 1 had not exited"), "{error}");
        assert!(error.contains("after rank 0"), "{error}");
        let mut failing = vec![spawn("sleep 30"), spawn("exit 3")];
        let error = supervise_ranks(&mut failing, Duration::from_secs(60)).unwrap_err();
        assert!(error.contains("rank 1 failed"), "{error}");
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "the stuck ranks were stopped"
        );
        let mut fine = vec![spawn("exit 0"), spawn("sleep 0.3")];
        supervise_ranks(&mut fine, Duration::from_secs(60)).unwrap();
    }
}
