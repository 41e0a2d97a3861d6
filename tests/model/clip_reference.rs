//! The Rust CLIP against the reference fixture made by `scripts/make-clip-fixture.py` from
//! Hugging Face `transformers` (model, preprocessing) and OpenAI's tokenizer.
//! Run with `--nocapture` to see the measured differences.

use std::path::{Path, PathBuf};

use gaze::vlm::clip::{preprocess, Clip, ClipConfig, ClipOptions, ClipTokenizer, Precision, Preprocess};
use image::RgbImage;
use serde::Deserialize;

const TOL: f32 = 1e-4;

#[derive(Deserialize)]
struct Reference {
    images: Vec<ImageRef>,
    texts: Vec<TextRef>,
    variant: Variant,
}

#[derive(Deserialize)]
struct ImageRef {
    file: String,
    preprocessed: String,
    pixel_sum: f64,
    embedding: Vec<f32>,
}

#[derive(Deserialize)]
struct TextRef {
    text: String,
    ids: Vec<i64>,
    hf_fast_agrees: bool,
    embedding: Vec<f32>,
}

#[derive(Deserialize)]
struct Variant {
    config: String,
    images: Vec<String>,
    image_embeddings: Vec<Vec<f32>>,
    texts: Vec<String>,
    text_embeddings: Vec<Vec<f32>>,
}

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/clip-tiny")
}

fn reference() -> Reference {
    serde_json::from_str(&std::fs::read_to_string(dir().join("reference.json")).unwrap()).unwrap()
}

/// The fixture model in f32 (the default, `Auto`, may pick bf16 on this CPU).
fn exact() -> Clip {
    Clip::load_with(&dir(), f32_options()).unwrap()
}

fn f32_options() -> ClipOptions {
    ClipOptions { precision: Precision::F32, ..Default::default() }
}

fn load_image(name: &str) -> RgbImage {
    image::open(dir().join(name)).unwrap().to_rgb8()
}

fn max_abs_diff(a: &[Vec<f32>], b: &[&[f32]]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| {
            assert_eq!(x.len(), y.len());
            x.iter().zip(y.iter()).map(|(p, q)| (p - q).abs())
        })
        .fold(0.0, f32::max)
}

#[test]
fn token_ids_are_openais_exactly() {
    let r = reference();
    let tok = ClipTokenizer::committed().unwrap();
    let mut fast_only = 0;
    for t in &r.texts {
        assert_eq!(tok.encode(&t.text).unwrap(), t.ids, "text {:?}", t.text);
        fast_only += usize::from(!t.hf_fast_agrees);
    }
    // The fixture holds texts where Hugging Face's fast tokenizer alone would be wrong, so
    // this test would catch a missing clean-up step.
    assert!(fast_only >= 3, "fixture lost its ftfy/html cases");
    assert!(r.texts.iter().any(|t| t.ids.len() == 77), "fixture lost its > 77 token text");
    eprintln!("token ids: {} texts identical to OpenAI's ({fast_only} where HF fast alone differs)", r.texts.len());
}

#[test]
fn image_embeddings_match_on_reference_pixels() {
    let r = reference();
    let clip = exact();
    // The reference's own 224x224 preprocessed images: resampling plays no part here.
    let imgs: Vec<RgbImage> = r.images.iter().map(|i| load_image(&i.preprocessed)).collect();
    let refs: Vec<&RgbImage> = imgs.iter().collect();
    let pixels = clip.preprocess().batch(&refs).unwrap();
    for (i, im) in r.images.iter().enumerate() {
        // A check of layout and normalization (channel order, mean/std), not of single
        // pixels: those are compared exactly in the preprocessing test. The 150528 values
        // each differ from the reference's by f32 rounding only, so the sums agree to ~1e-2.
        let sum = pixels.get(i as i64).sum(tch::Kind::Double).double_value(&[]);
        assert!((sum - im.pixel_sum).abs() < 0.1, "{}: pixel sum {sum} vs {}", im.file, im.pixel_sum);
    }
    let got = clip.encode_pixels(&pixels).unwrap();
    let want: Vec<&[f32]> = r.images.iter().map(|i| i.embedding.as_slice()).collect();
    let d = max_abs_diff(&got, &want);
    eprintln!("image embeddings, reference pixels: max |diff| = {d:.2e}");
    assert!(d <= TOL, "max abs diff {d}");
}

#[test]
fn preprocessing_reproduces_pillow_bicubic_and_crop() {
    let r = reference();
    let pre = Preprocess::clip(224);
    let mut worst = 0u8;
    for im in &r.images {
        let ours = pre.resize_and_crop(&load_image(&im.file)).unwrap();
        let theirs = load_image(&im.preprocessed);
        assert_eq!(ours.dimensions(), theirs.dimensions(), "{}", im.file);
        let d = ours.as_raw().iter().zip(theirs.as_raw()).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
        eprintln!("preprocessing {}: max |diff| = {d} levels of 255", im.file);
        worst = worst.max(d);
    }
    assert_eq!(worst, 0, "resize/crop differ from Pillow's by up to {worst} levels");

    // For scale: the image crate's CatmullRom is not Pillow's bicubic.
    let src = load_image(&r.images[1].file);
    let (w, h) = preprocess::short_side_size(src.width(), src.height(), 224);
    let cr = image::imageops::resize(&src, w, h, image::imageops::FilterType::CatmullRom);
    let cr = preprocess::center_crop(&cr, 224, 224);
    let theirs = load_image(&r.images[1].preprocessed);
    let d = cr.as_raw().iter().zip(theirs.as_raw()).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
    eprintln!("for comparison, image::CatmullRom on {}: max |diff| = {d} levels", r.images[1].file);
}

#[test]
fn image_embeddings_match_through_the_full_path() {
    let r = reference();
    let clip = exact();
    let imgs: Vec<RgbImage> = r.images.iter().map(|i| load_image(&i.file)).collect();
    let refs: Vec<&RgbImage> = imgs.iter().collect();
    let got = clip.encode_images(&refs).unwrap();
    let want: Vec<&[f32]> = r.images.iter().map(|i| i.embedding.as_slice()).collect();
    let d = max_abs_diff(&got, &want);
    eprintln!("image embeddings, full path from the original images: max |diff| = {d:.2e}");
    assert!(d <= TOL, "max abs diff {d}");
    for e in &got {
        let n: f32 = e.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-5);
    }
}

#[test]
fn text_embeddings_match_from_strings() {
    let r = reference();
    let clip = exact();
    let texts: Vec<&str> = r.texts.iter().map(|t| t.text.as_str()).collect();
    let want: Vec<&[f32]> = r.texts.iter().map(|t| t.embedding.as_slice()).collect();
    let got = clip.encode_texts(&texts).unwrap();
    let d = max_abs_diff(&got, &want);
    eprintln!("text embeddings ({} texts, batched): max |diff| = {d:.2e}", texts.len());
    assert!(d <= TOL, "max abs diff {d}");
    // One at a time: each runs only up to its own end-of-text token.
    for (t, w) in texts.iter().zip(&want) {
        let one = clip.encode_texts(&[t]).unwrap();
        let d1 = max_abs_diff(&one, &[w]);
        assert!(d1 <= TOL, "{t:?}: max abs diff {d1}");
    }
}

#[test]
fn running_the_full_context_changes_nothing() {
    let r = reference();
    let short = exact();
    let full = Clip::load_with(&dir(), ClipOptions { full_context: true, ..f32_options() }).unwrap();
    let texts: Vec<&str> = r.texts.iter().map(|t| t.text.as_str()).take(6).collect();
    let a = short.encode_texts(&texts).unwrap();
    let b = full.encode_texts(&texts).unwrap();
    let d = max_abs_diff(&a, &b.iter().map(Vec::as_slice).collect::<Vec<_>>());
    assert!(d <= 1e-5, "trimmed vs full context: {d}");
}

#[test]
fn other_activations_and_legacy_eos_follow_config() {
    let r = reference();
    let v = &r.variant;
    let config = ClipConfig::from_file(&dir().join(&v.config)).unwrap();
    assert_eq!(config.text_config.eos_token_id, 2);
    let clip = Clip::from_weights(
        config,
        &dir().join("model.safetensors"),
        ClipTokenizer::committed().unwrap(),
        Preprocess::clip(224),
        f32_options(),
        "variant".into(),
    )
    .unwrap();
    let imgs: Vec<RgbImage> = v.images.iter().map(|f| load_image(f)).collect();
    let got = clip.encode_images(&imgs.iter().collect::<Vec<_>>()).unwrap();
    let di = max_abs_diff(&got, &v.image_embeddings.iter().map(Vec::as_slice).collect::<Vec<_>>());
    let texts: Vec<&str> = v.texts.iter().map(String::as_str).collect();
    let got = clip.encode_texts(&texts).unwrap();
    let dt = max_abs_diff(&got, &v.text_embeddings.iter().map(Vec::as_slice).collect::<Vec<_>>());
    eprintln!("variant (gelu / gelu_new / eos 2): images {di:.2e}, texts {dt:.2e}");
    assert!(di <= TOL && dt <= TOL, "images {di}, texts {dt}");
    // The variant really is another model: the quick-GELU reference would not match it.
    let base: Vec<&[f32]> = r.images.iter().take(2).map(|i| i.embedding.as_slice()).collect();
    let images = clip.encode_images(&imgs.iter().collect::<Vec<_>>()).unwrap();
    assert!(max_abs_diff(&images, &base) > 1e-3);
}

#[test]
fn bf16_stays_close_to_f32() {
    let r = reference();
    let f32m = exact();
    let bf16 = Clip::load_with(&dir(), ClipOptions { precision: Precision::Bf16, ..Default::default() }).unwrap();
    assert_eq!(bf16.options().precision, Precision::Bf16);
    let texts: Vec<&str> = r.texts.iter().map(|t| t.text.as_str()).collect();
    let worst = |a: Vec<Vec<f32>>, b: Vec<Vec<f32>>| {
        a.iter().zip(&b).map(|(x, y)| 1.0 - x.iter().zip(y).map(|(p, q)| p * q).sum::<f32>()).fold(0.0, f32::max)
    };
    let t = worst(f32m.encode_texts(&texts).unwrap(), bf16.encode_texts(&texts).unwrap());
    let imgs: Vec<RgbImage> = r.images.iter().map(|i| load_image(&i.file)).collect();
    let refs: Vec<&RgbImage> = imgs.iter().collect();
    let i = worst(f32m.encode_images(&refs).unwrap(), bf16.encode_images(&refs).unwrap());
    eprintln!("tiny model, bf16 vs f32: max cosine distance texts {t:.2e}, images {i:.2e}");
    assert!(t < 1e-2 && i < 1e-2, "texts {t}, images {i}");
    assert!(t > 0.0 && i > 0.0, "bf16 path did not change anything: is it in use?");
}
