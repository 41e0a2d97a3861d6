//! Speed of CLIP ViT-B/32 (random weights with the shapes of openai/clip-vit-base-patch32's
//! config.json) on the CPU, 2 threads: one camera frame, one typical instruction.
//!
//! Baselines in the same run: f32 with the text run over the full 77-token context.
//! Optimized: text run only up to its end-of-text token; bf16 matrix products (AMX).
//! Before timing, prints how far bf16 embeddings are from f32 ones (cosine distance).
//!
//! `cargo bench --bench clip` (set GAZE_BENCH_THREADS to change the thread count).

use std::time::{Duration, Instant};

use criterion::{black_box, Criterion};
use gaze::vlm::clip::{Clip, ClipConfig, ClipOptions, Precision};
use image::RgbImage;
use rand::{Rng, SeedableRng};

const INSTRUCTION: &str = "find the red mug on the desk";

fn frame(seed: u64) -> RgbImage {
    // Smooth colour fields plus noise, 640x480 like a webcam frame.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (a, b, c): (f32, f32, f32) = (rng.gen_range(0.0..6.0), rng.gen_range(0.0..6.0), rng.gen_range(2.0..9.0));
    RgbImage::from_fn(640, 480, |x, y| {
        let (x, y) = (x as f32 / 640.0, y as f32 / 480.0);
        let n: f32 = rng.gen_range(-20.0..20.0);
        let px = |v: f32| (128.0 + 100.0 * v + n).clamp(0.0, 255.0) as u8;
        image::Rgb([px((x * c + a).sin()), px((y * c + b).cos()), px(((x + y) * c).sin())])
    })
}

fn cosine_distance(a: &[f32], b: &[f32]) -> f32 {
    1.0 - a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>()
}

fn report_bf16_drift(f32m: &Clip, bf16: &Clip) {
    let frames: Vec<RgbImage> = (0..8).map(frame).collect();
    let refs: Vec<&RgbImage> = frames.iter().collect();
    let ai = f32m.encode_images(&refs).unwrap();
    let bi = bf16.encode_images(&refs).unwrap();
    let img: Vec<f32> = ai.iter().zip(&bi).map(|(x, y)| cosine_distance(x, y)).collect();
    let texts = [
        INSTRUCTION,
        "find the mug",
        "look at my hands",
        "the keyboard and mouse",
        "point the camera at the monitor",
        "where is the plant?",
        "show me the window on the left",
        "a photo of a person sitting at a desk with a laptop and a cup of coffee",
    ];
    let a = f32m.encode_texts(&texts).unwrap();
    let b = bf16.encode_texts(&texts).unwrap();
    let txt: Vec<f32> = a.iter().zip(&b).map(|(x, y)| cosine_distance(x, y)).collect();
    let max = |v: &[f32]| v.iter().copied().fold(0.0, f32::max);
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    eprintln!(
        "bf16 vs f32 cosine distance (random ViT-B/32 weights): images max {:.2e} mean {:.2e}; texts max {:.2e} mean {:.2e}",
        max(&img),
        mean(&img),
        max(&txt),
        mean(&txt)
    );
    // For scale: how far apart two different inputs are.
    eprintln!(
        "for scale, f32 cosine distance between frames 0 and 1: {:.2e}, between texts 0 and 1: {:.2e}",
        cosine_distance(&ai[0], &ai[1]),
        cosine_distance(&a[0], &a[1])
    );
}

/// Min and median of `n` timed runs, printed before criterion's figures: on a shared
/// 2-core machine other processes stall OpenMP's barriers, which inflates criterion's mean,
/// while the minimum shows what the code costs when it has the cores.
fn min_median(name: &str, n: usize, mut f: impl FnMut()) {
    f();
    let mut t: Vec<f64> = (0..n)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    eprintln!("{name:<36} min {:7.2} ms   median {:7.2} ms   ({n} runs)", t[0], t[n / 2]);
}

fn main() {
    let threads = std::env::var("GAZE_BENCH_THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(2);
    tch::set_num_threads(threads);
    let config = ClipConfig::from_json(include_str!("../tests/fixtures/clip-tiny/vit-b32-config.json")).unwrap();
    let make = |options| Clip::random(config.clone(), 7, options).unwrap();
    let f32_full = make(ClipOptions { precision: Precision::F32, full_context: true });
    let f32m = make(ClipOptions { precision: Precision::F32, ..Default::default() });
    let bf16 = make(ClipOptions { precision: Precision::Bf16, ..Default::default() });
    let ids = f32m.tokenizer().encode(INSTRUCTION).unwrap();
    eprintln!("{threads} threads; instruction {INSTRUCTION:?} is {} tokens with start/end", ids.len());
    report_bf16_drift(&f32m, &bf16);

    let img = frame(42);
    let runs = 40;
    min_median("image f32 (baseline)", runs, || drop(f32m.encode_images(&[&img]).unwrap()));
    min_median("image bf16", runs, || drop(bf16.encode_images(&[&img]).unwrap()));
    min_median("text f32, full 77 tokens (baseline)", runs, || drop(f32_full.encode_texts(&[INSTRUCTION]).unwrap()));
    min_median("text f32, up to end-of-text", runs, || drop(f32m.encode_texts(&[INSTRUCTION]).unwrap()));
    min_median("text bf16, up to end-of-text", runs, || drop(bf16.encode_texts(&[INSTRUCTION]).unwrap()));

    let mut c = Criterion::default()
        .configure_from_args()
        .sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(6));

    let mut g = c.benchmark_group("clip_image_640x480");
    g.bench_function("preprocess_only", |b| b.iter(|| black_box(f32m.preprocess().pixels(&img).unwrap())));
    g.bench_function("f32_baseline", |b| b.iter(|| black_box(f32m.encode_images(&[&img]).unwrap())));
    g.bench_function("bf16", |b| b.iter(|| black_box(bf16.encode_images(&[&img]).unwrap())));
    g.finish();

    let mut g = c.benchmark_group("clip_text_instruction");
    g.bench_function("f32_full77_baseline", |b| b.iter(|| black_box(f32_full.encode_texts(&[INSTRUCTION]).unwrap())));
    g.bench_function("f32_to_eot", |b| b.iter(|| black_box(f32m.encode_texts(&[INSTRUCTION]).unwrap())));
    g.bench_function("bf16_to_eot", |b| b.iter(|| black_box(bf16.encode_texts(&[INSTRUCTION]).unwrap())));
    g.finish();

    c.final_summary();
}
