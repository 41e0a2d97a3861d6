//! The PB update's fused bf16 pass ([`LanePass`]): the buffer's rows split over lane
//! threads that live as long as the pass, each lane on AMX tiles (`pb_amx`) or through
//! libtorch's bf16 products, with every elementwise step in one fused pass (`kernels`).

use tch::{Kind, Tensor};

use super::PbPass;
use crate::spnpb::Spnpb;
use crate::store::N_U;

/// The bf16 update pass: bf16 matrix products into preallocated buffers, every
/// elementwise step fused into one pass (`kernels`); activations' derivatives and the loss
/// in fp32. Same maths as the reference ([`super::TorchPass`]). Each lane runs either on AMX tiles
/// (`pb_amx`, where the CPU has them) or through libtorch's products. The buffer's rows
/// are split into `lanes` that run on their own threads (the first on the caller's), each
/// with its own buffers and its own handles on the shared weights; their loss sums and
/// first-layer column sums are added up.
pub(crate) struct LanePass {
    b1: Vec<f32>,
    /// First layer, p part, row-major [N_p, h1].
    w1p: Vec<f32>,
    /// The caller's lane.
    lane: AnyLane,
    /// The other lanes, each on a thread of its own that lives as long as this pass (a
    /// thread per call would pay libtorch's per-thread set-up every time: measured slower
    /// than one lane).
    workers: Vec<LaneWorker>,
    /// Rows per lane at most.
    lane_rows: usize,
}

/// One lane's job: row blocks of the caller's buffers, read-only, and the pass's constants.
struct LaneJob {
    u: (*const f32, usize),
    s: (*const f32, usize),
    b1p: Vec<f32>,
    ic: f32,
    loss: (f32, f32, bool),
}

// SAFETY: the pointers are row blocks of tensors the caller owns and does not write; the
// caller blocks until every lane has answered, so they outlive the job.
unsafe impl Send for LaneJob {}

struct LaneWorker {
    jobs: Option<std::sync::mpsc::Sender<LaneJob>>,
    results: std::sync::mpsc::Receiver<(f64, Vec<f64>)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LaneWorker {
    fn start(mut lane: AnyLane) -> LaneWorker {
        let (jtx, jrx) = std::sync::mpsc::channel::<LaneJob>();
        let (rtx, rrx) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("gaze-pb-lane".into())
            .spawn(move || {
                // A new thread starts with libtorch's default thread count; the lanes are
                // the parallelism, so each multiplies on its own.
                tch::set_num_threads(1);
                let _g = tch::no_grad_guard();
                while let Some(job) = spin_recv(&jrx) {
                    // SAFETY: see `LaneJob`.
                    let (u, s) = unsafe {
                        (std::slice::from_raw_parts(job.u.0, job.u.1), std::slice::from_raw_parts(job.s.0, job.s.1))
                    };
                    if rtx.send(lane.pass(u, s, &job.b1p, job.ic, job.loss)).is_err() {
                        break;
                    }
                }
            })
            .expect("start a PB lane thread");
        LaneWorker { jobs: Some(jtx), results: rrx, thread: Some(thread) }
    }
}

/// Receives, spinning for a moment first: an update's epochs follow each other within
/// microseconds, and waking a sleeping thread costs more than that (measured on the
/// 2-core reference machine with libtorch lanes: 3.40 ms per update cycle with blocking
/// hand-offs, 3.07 ms with this spin).
fn spin_recv<T>(rx: &std::sync::mpsc::Receiver<T>) -> Option<T> {
    let start = std::time::Instant::now();
    while start.elapsed() < std::time::Duration::from_micros(200) {
        match rx.try_recv() {
            Ok(v) => return Some(v),
            Err(std::sync::mpsc::TryRecvError::Disconnected) => return None,
            Err(std::sync::mpsc::TryRecvError::Empty) => std::hint::spin_loop(),
        }
    }
    rx.recv().ok()
}

impl Drop for LaneWorker {
    fn drop(&mut self) {
        self.jobs.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One thread's share of the pass: on AMX tiles where the CPU has them, else through
/// libtorch's products.
enum AnyLane {
    Torch(Box<Lane>),
    #[cfg(target_arch = "x86_64")]
    Amx(Box<super::pb_amx::AmxLane>),
}

impl AnyLane {
    fn pass(&mut self, u: &[f32], s: &[f32], b1p: &[f32], ic: f32, loss: (f32, f32, bool)) -> (f64, Vec<f64>) {
        match self {
            AnyLane::Torch(l) => l.pass(u, s, b1p, ic, loss),
            #[cfg(target_arch = "x86_64")]
            AnyLane::Amx(l) => l.pass(u, s, b1p, ic, loss),
        }
    }
}

/// One thread's share of the pass through libtorch's products.
struct Lane {
    /// First layer, u part, row-major [N_u, h1].
    w1u: Vec<f32>,
    hidden: Vec<(Tensor, Vec<f32>)>,
    hidden_t: Vec<Tensor>,
    w_out: Tensor,
    b_out: Vec<f32>,
    w_out_t: Tensor,
    /// Per hidden layer (widths h1, h2, …): activations (bf16), 1 − t² (fp32), backward
    /// products and backward products × (1 − t²) (bf16).
    h: Vec<Tensor>,
    d: Vec<Vec<f32>>,
    gz: Vec<Tensor>,
    gb: Vec<Tensor>,
    /// Forward products of the hidden layers after the first, and of the output layer.
    z: Vec<Tensor>,
    out: Tensor,
    g_out: Tensor,
}

/// Rows below which a second lane costs more (thread start, a second set of small
/// products) than it saves.
const MIN_LANE_ROWS: usize = 48;

impl LanePass {
    /// `use_amx`: run the lanes on AMX tiles (only where [`super::amx_available`]).
    pub(crate) fn new(model: &Spnpb, n_max: usize, threads: usize, use_amx: bool) -> Self {
        let use_amx = use_amx && cfg!(target_arch = "x86_64");
        let fz = model.frozen();
        let v = |t: &Tensor| Vec::<f32>::try_from(t.reshape([-1])).expect("float tensor");
        let lanes_n = threads.clamp(1, 8);
        let lane_rows = n_max.div_ceil(lanes_n);
        // The libtorch lanes' bf16 weights (hidden, their transposes, output and its
        // transpose), shared by those lanes; not needed on AMX.
        let bf16 = |t: &Tensor| t.to_kind(Kind::BFloat16).contiguous();
        let torch = (!use_amx).then(|| {
            let hidden: Vec<(Tensor, Vec<f32>)> = fz.hidden.iter().map(|(w, b)| (bf16(w), v(b))).collect();
            let hidden_t: Vec<Tensor> = fz.hidden_t.iter().map(bf16).collect();
            (hidden, hidden_t, bf16(&fz.w_out), bf16(&fz.w_out_t))
        });
        let widths: Vec<i64> =
            std::iter::once(fz.w1u.size()[1]).chain(fz.hidden.iter().map(|(w, _)| w.size()[1])).collect();
        let n = lane_rows as i64;
        let buf = |w: i64| Tensor::zeros([n, w], (Kind::BFloat16, tch::Device::Cpu));
        let n_out = fz.w_out.size()[1];
        #[cfg(target_arch = "x86_64")]
        let amx = use_amx.then(|| std::sync::Arc::new(super::pb_amx::AmxWeights::new(model)));
        let mut lanes = (0..lanes_n).map(|_| {
            #[cfg(target_arch = "x86_64")]
            if let Some(w) = &amx {
                return AnyLane::Amx(Box::new(super::pb_amx::AmxLane::new(w.clone(), lane_rows)));
            }
            let (hidden, hidden_t, w_out, w_out_t) = torch.as_ref().expect("libtorch weights when not on AMX");
            AnyLane::Torch(Box::new(Lane {
                w1u: v(&fz.w1u),
                hidden: hidden.iter().map(|(w, b)| (w.shallow_clone(), b.clone())).collect(),
                hidden_t: hidden_t.iter().map(Tensor::shallow_clone).collect(),
                w_out: w_out.shallow_clone(),
                b_out: v(&fz.b_out),
                w_out_t: w_out_t.shallow_clone(),
                h: widths.iter().map(|&w| buf(w)).collect(),
                d: widths.iter().map(|&w| vec![0.0; (n * w) as usize]).collect(),
                gz: widths.iter().map(|&w| buf(w)).collect(),
                gb: widths.iter().map(|&w| buf(w)).collect(),
                z: widths[1..].iter().map(|&w| buf(w)).collect(),
                out: buf(n_out),
                g_out: buf(n_out),
            }))
        });
        let lane = lanes.next().expect("one lane at least");
        let workers = lanes.map(LaneWorker::start).collect();
        LanePass { b1: v(&fz.b1), w1p: v(fz.w1p.as_ref().expect("PB model")), lane, workers, lane_rows }
    }

    /// Whether the lanes run on AMX tiles.
    pub(crate) fn on_amx(&self) -> bool {
        !matches!(self.lane, AnyLane::Torch(_))
    }

    /// Loss and dL/dp for the first `u.size()[0]` rows (`u`, `s` normalized, fp32).
    pub(crate) fn loss_and_grad(&mut self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> (f64, Vec<f32>) {
        let cfg = model.net_config();
        let n = u.size()[0] as usize;
        let n_s = s.size()[1] as usize;
        let h1 = self.b1.len();
        let b1p: Vec<f32> = (0..h1)
            .map(|j| self.b1[j] + p.iter().enumerate().map(|(i, pi)| pi * self.w1p[i * h1 + j]).sum::<f32>())
            .collect();
        // SAFETY: `u` and `s` are contiguous fp32 CPU buffers only read while these live.
        let (uv, sv) = unsafe {
            (super::kernels::slice_of::<f32>(u, Kind::Float), super::kernels::slice_of::<f32>(s, Kind::Float))
        };
        let count = (n * n_s) as f64;
        let ic = (1.0 / count) as f32;
        let wanted = n.div_ceil(MIN_LANE_ROWS).clamp(1, self.workers.len() + 1);
        let per = n.div_ceil(wanted).min(self.lane_rows);
        let parts = n.div_ceil(per);
        let loss_kind = (cfg.log_var_min as f32, cfg.log_var_max as f32, cfg.stochastic);
        let stochastic = cfg.stochastic;
        let block = |k: usize| (k * per, ((k + 1) * per).min(n));
        let mut sent = 0;
        for (k, w) in self.workers.iter().enumerate().take(parts - 1) {
            let (r0, r1) = block(k + 1);
            let (us, ss) = (&uv[r0 * N_U..r1 * N_U], &sv[r0 * n_s..r1 * n_s]);
            let job = LaneJob {
                u: (us.as_ptr(), us.len()),
                s: (ss.as_ptr(), ss.len()),
                b1p: b1p.clone(),
                ic,
                loss: loss_kind,
            };
            if w.jobs.as_ref().is_none_or(|tx| tx.send(job).is_err()) {
                break;
            }
            sent += 1;
        }
        let (r0, r1) = block(0);
        let mut results = vec![self.lane.pass(&uv[r0 * N_U..r1 * N_U], &sv[r0 * n_s..r1 * n_s], &b1p, ic, loss_kind)];
        // Every job's answer is awaited before `u` and `s` can be touched again.
        for w in &self.workers[..sent] {
            results.push(spin_recv(&w.results).expect("a PB lane thread has stopped"));
        }
        assert_eq!(sent, parts - 1, "a PB lane thread has stopped");
        let mut total = 0.0;
        let mut colsum = vec![0f64; h1];
        for (t, c) in &results {
            total += t;
            colsum.iter_mut().zip(c).for_each(|(a, b)| *a += b);
        }
        let loss = if stochastic { 0.5 * (total / count + crate::spnpb::net::LN_2PI) } else { total / count };
        let gp = (0..p.len())
            .map(|i| colsum.iter().enumerate().map(|(j, c)| c * self.w1p[i * h1 + j] as f64).sum::<f64>() as f32)
            .collect();
        (loss, gp)
    }
}

impl Lane {
    /// Forward and backward over `rows = u.len() / N_U` rows: returns the loss sum (NLL:
    /// Σ (log σ̂² + r²/σ̂²); MSE: Σ r²) and Σ_rows ∂L/∂z₁ (gradients scaled by `ic`).
    fn pass(
        &mut self,
        u: &[f32],
        s: &[f32],
        b1p: &[f32],
        ic: f32,
        (lv_min, lv_max, stochastic): (f32, f32, bool),
    ) -> (f64, Vec<f64>) {
        use super::kernels as k;
        let n = (u.len() / N_U) as i64;
        let m = n as usize;
        let h1 = b1p.len();
        let rows = |t: &Tensor| t.narrow(0, 0, n);
        let mut colsum = vec![0f64; h1];
        // SAFETY: (all slices below) every tensor is a contiguous CPU buffer of the stated
        // kind owned by this lane (row blocks of its own buffers), and each is either only
        // read or only written while its slice lives; no two slices alias.
        let total = unsafe {
            let mut h0 = rows(&self.h[0]);
            k::first_layer_fwd(u, &self.w1u, b1p, k::slice_of_mut(&mut h0, Kind::BFloat16), &mut self.d[0][..m * h1]);
            for (l, (w, b)) in self.hidden.iter().enumerate() {
                let z = rows(&self.z[l]);
                let _ = rows(&self.h[l]).mm_out(&z, w);
                let mut h = rows(&self.h[l + 1]);
                let len = m * b.len();
                k::tanh_fwd_bf16(
                    k::slice_of(&z, Kind::BFloat16),
                    b,
                    k::slice_of_mut(&mut h, Kind::BFloat16),
                    &mut self.d[l + 1][..len],
                );
            }
            let last = self.h.len() - 1;
            let out = rows(&self.out);
            let _ = rows(&self.h[last]).mm_out(&out, &self.w_out);
            let mut g_out = rows(&self.g_out);
            let total = if stochastic {
                k::nll_grad(
                    k::slice_of(&out, Kind::BFloat16),
                    &self.b_out,
                    s,
                    lv_min,
                    lv_max,
                    ic,
                    k::slice_of_mut(&mut g_out, Kind::BFloat16),
                )
            } else {
                k::mse_grad(
                    k::slice_of(&out, Kind::BFloat16),
                    &self.b_out,
                    s,
                    ic,
                    k::slice_of_mut(&mut g_out, Kind::BFloat16),
                )
            };
            let _ = g_out.mm_out(&rows(&self.gz[last]), &self.w_out_t);
            for i in (0..=last).rev() {
                let gz = rows(&self.gz[i]);
                let len = gz.numel();
                if i == 0 {
                    k::mul_d_colsum(k::slice_of(&gz, Kind::BFloat16), &self.d[0][..len], &mut colsum);
                } else {
                    let mut gb = rows(&self.gb[i]);
                    k::mul_d_bf16(
                        k::slice_of(&gz, Kind::BFloat16),
                        &self.d[i][..len],
                        k::slice_of_mut(&mut gb, Kind::BFloat16),
                    );
                    let _ = gb.mm_out(&rows(&self.gz[i - 1]), &self.hidden_t[i - 1]);
                }
            }
            total
        };
        (total, colsum)
    }
}

impl PbPass for LanePass {
    fn loss_and_grad(&mut self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> (f64, Vec<f32>) {
        LanePass::loss_and_grad(self, model, u, s, p)
    }
    fn fp32_loss(&self, _: &Spnpb, _: &Tensor, _: &Tensor, _: &[f32]) -> Option<f64> {
        None
    }
    fn name(&self) -> &'static str {
        if self.on_amx() {
            "lanes_bf16_amx"
        } else {
            "lanes_bf16_torch"
        }
    }
}
