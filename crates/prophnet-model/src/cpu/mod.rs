//! The CPU kernels, and the one place that decides whether they run.
//!
//! A reader of the paper reads `src/` (encoders, gMLP, attention, proposals,
//! anchors, AiP, hydra heads, NMS, loss): those layers are written with candle's
//! ops, which are also the *reference path*. Where a fast CPU kernel exists, a layer
//! asks [`runs`] — CPU, f32, a CPU with FMA, and the kernel family enabled on this
//! thread ([`with_kernels`]) — and calls it instead:
//!
//! - [`encoder`]: the one-block gMLP encoders with the input projection folded in,
//!   and the fused gating unit (inference);
//! - [`attention`]: the attention core over valid keys (inference);
//! - [`training`]: ops with fused backward passes — LayerNorm, GELU′, dense layers,
//!   masked softmax, the spatial gating unit, masked max-pool (training and any
//!   other call that needs gradients);
//! - [`activation`]: parallel GELU with a rational tanh;
//! - [`matmul`]: the register-blocked single-threaded GEMM core inside the kernels.
//!
//! The kernels know no layer of the paper: they take parameters as plain tensor
//! views ([`LinearWeights`], [`NormWeights`], [`GatingWeights`], [`BlockWeights`])
//! that the layers hand them.

use candle_core::{CpuStorage, DType, Layout, Result, Tensor};

pub mod activation;
pub mod attention;
pub mod encoder;
pub mod matmul;
pub mod training;

thread_local! {
    static TRAINING_SCOPE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `work` with this thread in (or out of) a training forward pass, like
/// `torch.enable_grad()`: layers without a train flag of their own (dense layers) use
/// the training kernels inside it — one graph node with a fused backward — and
/// candle's matmul outside it, which is faster when no gradient is taken.
/// [`crate::ProphNet::forward_t`] sets it from its `train` argument.
pub fn with_training_scope<R>(training: bool, work: impl FnOnce() -> R) -> R {
    with_thread_setting(&TRAINING_SCOPE, training, work)
}

/// Runs `work` with the thread-local `setting` set to `value`, restoring the previous
/// value afterwards (also when `work` panics).
fn with_thread_setting<T: Copy + 'static, R>(
    setting: &'static std::thread::LocalKey<std::cell::Cell<T>>,
    value: T,
    work: impl FnOnce() -> R,
) -> R {
    struct Restore<T: Copy + 'static>(&'static std::thread::LocalKey<std::cell::Cell<T>>, T);
    impl<T: Copy + 'static> Drop for Restore<T> {
        fn drop(&mut self) {
            self.0.with(|cell| cell.set(self.1));
        }
    }
    let _restore = Restore(setting, setting.with(|cell| cell.replace(value)));
    work()
}

/// Whether this thread is inside a training forward pass ([`with_training_scope`]).
pub fn in_training_scope() -> bool {
    TRAINING_SCOPE.with(std::cell::Cell::get)
}

/// A dense layer's parameters as the kernels read them (`weight`: (out, in)).
#[derive(Debug, Clone, Copy)]
pub struct LinearWeights<'a> {
    pub weight: &'a Tensor,
    pub bias: Option<&'a Tensor>,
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

/// A family of fast kernels, as [`runs`] checks it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// [`encoder`]'s fused gMLP blocks (evaluation).
    Encoders,
    /// [`encoder::FusedEncoder`]: a one-block encoder with its input projection folded in.
    FoldedEncoder,
    /// [`attention::attention_core`] (evaluation).
    Attention,
    /// [`training`]'s ops with fused backward passes.
    Training,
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
    }
}

/// Which fast CPU kernels may run. All on by default; [`with_kernels`] changes the
/// set for a scope on one thread (like `torch.no_grad()`), which the tests and
/// `prophnet-cli bench` use to compare against the reference path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Kernels {
    /// Fused gMLP blocks (this module): GELU, gating norm, masked mixing and gate
    /// in one pass per sequence; off: composed candle ops.
    pub encoders: bool,
    /// With `encoders`: one-block encoders as a single [`FusedEncoder`] with the
    /// input projection folded into the block; off: block by block, op for op.
    pub fold_input: bool,
    /// The fused attention core ([`crate::cpu::attention`]); off: composed ops.
    pub attention: bool,
    /// Ops with fused backward passes ([`crate::cpu::training`]: LayerNorm in
    /// training, GELU′, dense layers in a training pass, the masked attention
    /// softmax, the gating unit, the max-pool, Adam); off: candle's composed ops and
    /// their autograd.
    pub training: bool,
}

impl Kernels {
    pub const ALL: Self = Self {
        encoders: true,
        fold_input: true,
        attention: true,
        training: true,
    };
    /// The reference path: candle's composed ops and matmul only.
    pub const NONE: Self = Self {
        encoders: false,
        fold_input: false,
        attention: false,
        training: false,
    };
}

thread_local! {
    static KERNELS: std::cell::Cell<Kernels> = const { std::cell::Cell::new(Kernels::ALL) };
}

/// Runs `work` on this thread with only the fast kernels in `kernels` enabled.
pub fn with_kernels<R>(kernels: Kernels, work: impl FnOnce() -> R) -> R {
    with_thread_setting(&KERNELS, kernels, work)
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

/// Σ f(v) over `values`, accumulated in 16 lanes so that it vectorises (the order
/// differs from a sequential sum only by rounding).
#[inline(always)]
pub(crate) fn lane_sum_by(values: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = values.chunks_exact(16);
    for chunk in &mut chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += f(v);
        }
    }
    lanes.iter().sum::<f32>() + chunks.remainder().iter().map(|&v| f(v)).sum::<f32>()
}

/// Σ a_i·b_i in 16 lanes (vectorises).
#[inline(always)]
pub(crate) fn lane_sum_by_pair(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks_a = a.chunks_exact(16);
    let mut chunks_b = b.chunks_exact(16);
    for (ca, cb) in (&mut chunks_a).zip(&mut chunks_b) {
        for ((lane, &x), &y) in lanes.iter_mut().zip(ca).zip(cb) {
            *lane = x.mul_add(y, *lane);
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
