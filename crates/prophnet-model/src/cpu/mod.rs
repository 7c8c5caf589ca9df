//! The CPU kernels, one file per op, and the one place that decides whether they
//! run.
//!
//! A reader of the paper reads `src/` (encoders, gMLP, attention, proposals,
//! anchors, AiP, hydra heads, NMS, loss): those layers are written with candle's
//! ops, which are also the *reference path*. Each op a layer uses is one call into
//! this module — [`layer_norm`], [`linear`], [`norm_linear`], [`gelu`], [`gelu_gate`] /
//! [`gelu_gate_at`] (the gMLP gating unit), [`attention`], [`masked_max_pool`],
//! [`dropout`], [`folded_encoder`], and [`adam_update`] for the optimizer — which
//! runs the op's fast kernel where [`runs`] allows it (CPU, f32, a CPU with FMA, and
//! the kernel family enabled on this thread, [`with_kernels`]) and otherwise the
//! candle ops the layer hands it as its reference. One file per op holds its
//! dispatch, its inference kernel, its training forward and backward, and its tests:
//!
//! - [`layer_norm`], [`linear`], [`gelu`], [`dropout`], [`max_pool`], [`adam`];
//! - [`norm_linear`]: a LayerNorm and the dense layer after it as one training node;
//! - [`spatial_gate`]: the gating unit (evaluation kernel; `training`: the op with
//!   its fused backward);
//! - [`attention`]: the attention core over valid keys (evaluation, and training
//!   with its backward);
//! - [`encoder`]: the one-block gMLP encoders with the input projection folded in;
//! - [`matmul`]: the register-blocked single-threaded GEMM core inside the kernels;
//! - [`prepared`]: weights packed or folded once for a kernel, kept while fixed.
//!
//! The kernels know no layer of the paper: they take parameters as plain tensor
//! views ([`LinearWeights`], [`NormWeights`], [`GatingWeights`], [`BlockWeights`])
//! that the layers hand them.

use candle_core::{CpuStorage, DType, Device, Layout, Result, Tensor};

pub mod adam;
pub mod attention;
pub mod dropout;
pub mod encoder;
pub mod feed_forward;
pub mod gelu;
pub mod layer_norm;
pub mod linear;
pub mod matmul;
pub mod max_pool;
pub mod norm_linear;
pub mod prepared;
pub mod spatial_gate;

pub use adam::{adam_update, AdamHyper};
pub use attention::attention;
pub use dropout::dropout;
pub use encoder::{folded_encoder, EncoderOutput, FoldedEncoderWeights};
pub use feed_forward::feed_forward_residual;
pub use gelu::gelu;
pub use layer_norm::layer_norm;
pub use linear::linear;
pub use max_pool::masked_max_pool;
pub use norm_linear::norm_linear;
pub use prepared::Prepared;
pub use spatial_gate::{gelu_gate, gelu_gate_at};

/// A dense layer's parameters as the kernels read them (`weight`: (out, in)).
#[derive(Debug, Clone, Copy)]
pub struct LinearWeights<'a> {
    pub weight: &'a Tensor,
    pub bias: Option<&'a Tensor>,
    /// Where the layer keeps its weight packed for the tiled GEMM (evaluation with
    /// fixed weights, [`Prepared`]); `None`: packed per call.
    pub packed: Option<&'a Prepared<matmul::PackedB>>,
}

/// A LayerNorm's parameters.
#[derive(Debug, Clone, Copy)]
pub struct NormWeights<'a> {
    pub weight: &'a Tensor,
    pub bias: &'a Tensor,
    pub eps: f64,
}

/// A gMLP spatial gating unit's parameters (`spatial_weight`: (S, S), `spatial_bias`: (S)).
#[derive(Debug, Clone, Copy)]
pub struct GatingWeights<'a> {
    pub norm: NormWeights<'a>,
    pub spatial_weight: &'a Tensor,
    pub spatial_bias: &'a Tensor,
}

/// One pre-norm gMLP block's parameters.
#[derive(Debug, Clone, Copy)]
pub struct BlockWeights<'a> {
    pub norm: NormWeights<'a>,
    pub channel_in: LinearWeights<'a>,
    pub gating: GatingWeights<'a>,
    pub channel_out: LinearWeights<'a>,
}

impl<'a> LinearWeights<'a> {
    /// The tensors (weight, bias).
    pub fn tensors(&self) -> impl Iterator<Item = &'a Tensor> {
        std::iter::once(self.weight).chain(self.bias)
    }
}

impl<'a> NormWeights<'a> {
    /// The tensors (weight, bias).
    pub fn tensors(&self) -> [&'a Tensor; 2] {
        [self.weight, self.bias]
    }
}

impl<'a> BlockWeights<'a> {
    /// Every tensor of the block.
    pub fn tensors(&self) -> Vec<&'a Tensor> {
        let mut all: Vec<&Tensor> = self.norm.tensors().into();
        all.extend(self.channel_in.tensors());
        all.extend(self.gating.norm.tensors());
        all.extend([self.gating.spatial_weight, self.gating.spatial_bias]);
        all.extend(self.channel_out.tensors());
        all
    }
}

/// A family of fast kernels, as [`runs`] checks it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// The fused gMLP gating unit in evaluation ([`spatial_gate::gating`]).
    Encoders,
    /// [`encoder::FusedEncoder`]: a one-block encoder with its input projection folded in.
    FoldedEncoder,
    /// [`attention::attention_core`] (evaluation).
    Attention,
    /// The ops with fused backward passes (training; also the max-pool and the
    /// gating unit wherever the evaluation kernels do not run).
    Training,
    /// [`gelu::parallel_gelu`].
    Activation,
}

/// The one dispatch point: whether the fast kernel family `kernel` runs on `x` —
/// a CPU f32 tensor, a CPU with FMA, and the family enabled on this thread.
pub fn runs(kernel: Kernel, x: &Tensor) -> bool {
    if !x.device().is_cpu() || x.dtype() != DType::F32 {
        return false;
    }
    let enabled = enabled_kernels();
    match kernel {
        Kernel::Encoders => enabled.encoders,
        Kernel::FoldedEncoder => enabled.encoders && enabled.fold_input,
        Kernel::Attention => enabled.attention,
        Kernel::Training => enabled.training,
        Kernel::Activation => enabled.activation,
    }
}

/// Which fast CPU kernels may run. All on by default; [`with_kernels`] changes the
/// set for a scope on one thread (like `torch.no_grad()`), which the tests and
/// `prophnet-cli bench` use to compare against the reference path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Kernels {
    /// Fused gMLP gating units in evaluation ([`spatial_gate::gating`]): GELU,
    /// gating norm, masked mixing and gate in one pass per sequence; off: composed
    /// candle ops.
    pub encoders: bool,
    /// With `encoders`: one-block encoders as a single [`FusedEncoder`] with the
    /// input projection folded into the block; off: block by block, op for op.
    pub fold_input: bool,
    /// The fused attention core in evaluation ([`attention::attention_core`]); off:
    /// composed ops.
    pub attention: bool,
    /// Ops with fused backward passes (LayerNorm in training, GELU′, dense layers with
    /// a bias — also their forward in evaluation —, the attention core, the gating
    /// unit, the max-pool, dropout, Adam); off: candle's composed ops and their
    /// autograd.
    pub training: bool,
    /// The parallel GELU ([`gelu::parallel_gelu`]); off: candle's `gelu`.
    pub activation: bool,
}

impl Kernels {
    pub const ALL: Self = Self {
        encoders: true,
        fold_input: true,
        attention: true,
        training: true,
        activation: true,
    };
    /// The reference path: candle's composed ops and matmul only.
    pub const NONE: Self = Self {
        encoders: false,
        fold_input: false,
        attention: false,
        training: false,
        activation: false,
    };
}

thread_local! {
    static KERNELS: std::cell::Cell<Kernels> = const { std::cell::Cell::new(Kernels::ALL) };
}

/// Runs `work` on this thread with only the fast kernels in `kernels` enabled,
/// restoring the previous set afterwards (also when `work` panics).
pub fn with_kernels<R>(kernels: Kernels, work: impl FnOnce() -> R) -> R {
    struct Restore(Kernels);
    impl Drop for Restore {
        fn drop(&mut self) {
            KERNELS.with(|cell| cell.set(self.0));
        }
    }
    let _restore = Restore(KERNELS.with(|cell| cell.replace(kernels)));
    work()
}

/// Runs `work` on this thread on the reference path ([`Kernels::NONE`]): every
/// layer runs candle's composed ops, which the fast kernels are tested
/// and benchmarked against.
pub fn with_reference_path<R>(work: impl FnOnce() -> R) -> R {
    with_kernels(Kernels::NONE, work)
}

/// The fast kernels enabled on this thread: none on CPUs without FMA, where the
/// kernels' `mul_add` would be a library call.
pub fn enabled_kernels() -> Kernels {
    static FMA: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    if !*FMA.get_or_init(matmul::cpu_has_fma) {
        return Kernels::NONE;
    }
    KERNELS.with(|set| set.get())
}

thread_local! {
    /// Fast CPU kernel launches made from this thread (every fused op's CPU forward
    /// counts one), so tests can assert that the fast path really ran.
    static FAST_KERNEL_CALLS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// How many fast-kernel launches this thread has made so far.
pub fn fast_kernel_calls() -> usize {
    FAST_KERNEL_CALLS.with(std::cell::Cell::get)
}

pub(crate) fn count_fast_kernel_call() {
    FAST_KERNEL_CALLS.with(|calls| calls.set(calls.get() + 1));
}

/// Runs `work` on the first thread of the current rayon pool — the global one unless the
/// caller is already inside a pool, in which case `work` runs where it is — with the
/// caller's kernel set ([`with_kernels`]), and counts its kernel launches
/// ([`fast_kernel_calls`]) as the caller's.
///
/// Why: the kernels and candle's GEMM split their work over the pool's threads, and
/// the caller waits for them between its own (serial) ops. Called from outside the
/// pool, that is one thread more than the pool has: on 2 cores the main thread and
/// 2 workers spinning for work took turns (`sched_yield` and the scheduler ≈ 8 % of
/// a small-32 training step in `perf`). Run from a worker, the caller's own thread
/// takes part in every split, and the process has as many busy threads as the pool
/// (docs/design.md, "Threads").
///
/// Only for work that does not wait on other threads that need the pool (a
/// data-parallel replica's all-reduce does; its steps stay where they are): a
/// blocked worker runs nothing else, so on a one-thread pool such a wait would never end.
/// Work on another `device` (a GPU, whose driver state is per thread) runs in place.
/// Every pool thread runs a no-op first (`rayon::broadcast`), so a call may wait for
/// the job another thread is running (e.g. a data loader's scene) to finish.
pub fn on_compute_pool<R: Send>(device: &Device, work: impl FnOnce() -> R + Send) -> R {
    if !device.is_cpu() || rayon::current_thread_index().is_some() {
        return work();
    }
    let kernels = KERNELS.with(std::cell::Cell::get);
    // Always the pool's first thread, not whichever is free: the allocator keeps a
    // heap per thread, and memory is best reused by the thread that freed it — so
    // every step, and what the caller built on the pool before (`bench` builds its
    // model there), share one heap.
    let work = std::sync::Mutex::new(Some(work));
    let mut results = rayon::broadcast(|context| {
        if context.index() != 0 {
            return None;
        }
        let work = work
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take()?;
        Some(with_kernels(kernels, || {
            let before = fast_kernel_calls();
            let result = work();
            (result, fast_kernel_calls() - before)
        }))
    });
    let (result, calls) = results
        .swap_remove(0)
        .expect("a rayon pool has a thread 0, which ran the work");
    FAST_KERNEL_CALLS.with(|count| count.set(count.get() + calls));
    result
}

/// Whether this CPU runs the fast kernels at all (FMA); where it does not, the
/// kernel-equivalence tests say so and compare nothing.
pub fn fast_kernels_available() -> bool {
    matmul::cpu_has_fma()
}

/// Runs `work` compiled with the best SIMD instruction set this CPU supports.
pub(crate) fn with_simd<R>(work: impl FnOnce() -> R) -> R {
    struct Work<F>(F);
    impl<R, F: FnOnce() -> R> pulp::WithSimd for Work<F> {
        type Output = R;
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _simd: S) -> R {
            (self.0)()
        }
    }
    pulp::Arch::new().dispatch(Work(work))
}

/// The contiguous f32 slice of a custom op's argument.
pub(crate) fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> Result<&'a [f32]> {
    let CpuStorage::F32(values) = storage else {
        candle_core::bail!("{what}: fused kernels support f32 only")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{what}: fused kernels need a contiguous input")
    };
    Ok(&values[start..end])
}

/// Channels a row kernel keeps in registers at once: 32 f32 (four AVX2 vectors, two
/// AVX-512 ones).
pub(crate) const CHANNEL_BLOCK: usize = 32;

/// A row operation written once for a block of `W` channels starting at column
/// `first`, so that its accumulators stay in registers across an inner loop (an
/// input-feature or sequence-step loop) instead of a load and store of the whole row
/// per iteration. [`for_each_channel_block`] runs it over a row.
pub(crate) trait ChannelBlock {
    fn block<const W: usize>(&mut self, first: usize, out: &mut [f32; W]);
}

/// Runs `op` over `out` in [`CHANNEL_BLOCK`]-wide blocks, then one channel at a time
/// for the remainder. Each channel's arithmetic is whatever `op` does for it, the same
/// in either kind of block.
#[inline(always)]
pub(crate) fn for_each_channel_block(out: &mut [f32], op: &mut impl ChannelBlock) {
    let wide = out.len() - out.len() % CHANNEL_BLOCK;
    let (head, tail) = out.split_at_mut(wide);
    for (b, chunk) in head.chunks_exact_mut(CHANNEL_BLOCK).enumerate() {
        let chunk: &mut [f32; CHANNEL_BLOCK] = chunk.try_into().expect("a full block");
        op.block(b * CHANNEL_BLOCK, chunk);
    }
    for (c, value) in tail.iter_mut().enumerate() {
        op.block(wide + c, std::array::from_mut(value));
    }
}

/// `W` consecutive values of `values` from `first`, as an array reference.
#[inline(always)]
pub(crate) fn block_of<const W: usize>(values: &[f32], first: usize) -> &[f32; W] {
    values[first..first + W].try_into().expect("W values")
}

/// Σ f(v) over `values`, accumulated in 16 lanes so that it vectorises (the order
/// differs from a sequential sum only by rounding).
#[allow(clippy::needless_range_loop)]
#[inline(always)]
pub(crate) fn lane_sum_by(values: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = values.chunks_exact(16);
    // Indexed loops over fixed-size arrays: written with iterators the lanes stayed
    // sixteen scalars (vmulss/vaddss in `perf annotate`).
    for chunk in &mut chunks {
        let chunk: &[f32; 16] = chunk.try_into().expect("16-wide chunk");
        for j in 0..16 {
            lanes[j] += f(chunk[j]);
        }
    }
    lanes.iter().sum::<f32>() + chunks.remainder().iter().map(|&v| f(v)).sum::<f32>()
}

/// Σ a_i·b_i in 16 lanes (vectorises).
#[allow(clippy::needless_range_loop)]
#[inline(always)]
pub(crate) fn lane_sum_by_pair(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks_a = a.chunks_exact(16);
    let mut chunks_b = b.chunks_exact(16);
    for (ca, cb) in (&mut chunks_a).zip(&mut chunks_b) {
        let ca: &[f32; 16] = ca.try_into().expect("16-wide chunk");
        let cb: &[f32; 16] = cb.try_into().expect("16-wide chunk");
        for j in 0..16 {
            lanes[j] = ca[j].mul_add(cb[j], lanes[j]);
        }
    }
    let tail: f32 = chunks_a
        .remainder()
        .iter()
        .zip(chunks_b.remainder())
        .map(|(x, y)| x * y)
        .sum();
    lanes.iter().sum::<f32>() + tail
}

/// A tensor's values as f32 on the host.
pub(crate) fn f32_values(tensor: &Tensor) -> Result<Vec<f32>> {
    tensor.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
}

/// Rows per rayon task: about 16k values, so that a task outweighs its scheduling.
pub(crate) fn rows_per_task(width: usize) -> usize {
    ((1 << 14) / width.max(1)).max(1)
}

/// Adds per-task partial sums into `sums` (in task order, so results are the same
/// for the same split of the work).
pub(crate) fn add_partials(partials: Vec<Vec<f32>>, sums: &mut [f32]) {
    for partial in partials {
        for (sum, value) in sums.iter_mut().zip(partial) {
            *sum += value;
        }
    }
}

pub(crate) fn check_width(what: &str, layout: &Layout, width: usize) -> Result<usize> {
    let dims = layout.dims();
    let last = dims.last().copied().unwrap_or(0);
    if last != width || width == 0 {
        candle_core::bail!(
            "{what}: last dimension {last} does not match the parameter width {width}"
        );
    }
    Ok(layout.shape().elem_count() / width)
}

/// What the op files' tests share: finite differences, probes, tolerances.
#[cfg(test)]
pub(crate) mod test_support {
    use candle_core::{DType, Device, Tensor};

    /// Central finite differences of `loss(x)` along every coordinate of `x`
    /// (f64 on the host, evaluated through `f32` tensors).
    pub(crate) fn finite_difference(
        x: &[f32],
        shape: &[usize],
        loss: &dyn Fn(&Tensor) -> f64,
    ) -> Vec<f64> {
        let h = 1e-2f32;
        (0..x.len())
            .map(|i| {
                let mut plus = x.to_vec();
                plus[i] += h;
                let mut minus = x.to_vec();
                minus[i] -= h;
                let at = |v: Vec<f32>| loss(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap());
                (at(plus) - at(minus)) / (2.0 * f64::from(h))
            })
            .collect()
    }

    pub(crate) fn weighted_sum(y: &Tensor, probe: &Tensor) -> f64 {
        (y * probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    pub(crate) fn assert_close(what: &str, analytic: &[f32], numeric: &[f64], tolerance: f64) {
        assert_eq!(analytic.len(), numeric.len(), "{what}: lengths");
        for (i, (&a, &n)) in analytic.iter().zip(numeric).enumerate() {
            let error = (f64::from(a) - n).abs();
            assert!(
                error <= tolerance * (1.0 + n.abs()),
                "{what}[{i}]: analytic {a} vs finite difference {n}"
            );
        }
    }

    pub(crate) fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    pub(crate) fn skip_without_fma(name: &str) -> bool {
        if !crate::cpu::fast_kernels_available() {
            eprintln!("SKIPPED {name}: this CPU has no FMA, so the training kernels never run");
            return true;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::{
        block_of, count_fast_kernel_call, enabled_kernels, fast_kernel_calls,
        for_each_channel_block, on_compute_pool, with_kernels, ChannelBlock, Device, Kernels,
        CHANNEL_BLOCK,
    };

    /// Every channel of a row is visited once, with its own column, in the wide blocks
    /// and in the remainder (a width that is not a multiple of the block).
    #[test]
    fn channel_blocks_cover_every_channel_once() {
        struct Scaled<'a>(&'a [f32]);
        impl ChannelBlock for Scaled<'_> {
            fn block<const W: usize>(&mut self, first: usize, out: &mut [f32; W]) {
                for (o, v) in out.iter_mut().zip(block_of::<W>(self.0, first)) {
                    *o += 2.0 * v;
                }
            }
        }
        for width in [
            0,
            1,
            CHANNEL_BLOCK - 1,
            CHANNEL_BLOCK,
            2 * CHANNEL_BLOCK + 7,
        ] {
            let source: Vec<f32> = (0..width).map(|c| c as f32).collect();
            let mut out = vec![1f32; width];
            for_each_channel_block(&mut out, &mut Scaled(&source));
            let expected: Vec<f32> = source.iter().map(|v| 1.0 + 2.0 * v).collect();
            assert_eq!(out, expected, "width {width}");
        }
    }

    /// The work runs on the pool's first thread with the caller's kernel set, its kernel launches
    /// count as the caller's, and a call from inside the pool runs in place.
    #[test]
    fn compute_pool_work_keeps_the_callers_kernels_and_counts() {
        let before = fast_kernel_calls();
        let (on_worker, kernels, nested_same_thread) = with_kernels(Kernels::NONE, || {
            on_compute_pool(&Device::Cpu, || {
                count_fast_kernel_call();
                count_fast_kernel_call();
                let outer = std::thread::current().id();
                let inner = on_compute_pool(&Device::Cpu, || std::thread::current().id());
                (
                    rayon::current_thread_index(),
                    enabled_kernels(),
                    inner == outer,
                )
            })
        });
        assert_eq!(
            on_worker,
            Some(0),
            "the work did not run on the pool's first thread"
        );
        assert_eq!(
            kernels,
            Kernels::NONE,
            "the caller's kernel set was not carried over"
        );
        assert!(nested_same_thread, "a nested call moved to another thread");
        assert_eq!(
            fast_kernel_calls() - before,
            2,
            "kernel launches not counted"
        );
    }
}
