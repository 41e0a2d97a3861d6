//! The simulator's stand-in for CLIP: an honest oracle with CLIP's interface.
//!
//! Image side: from the renderer's object-id map, every visible object adds its concept
//! vector, weighted by how much of the image it covers and how near the centre it is;
//! scene-wide terms add the light level and whether a person is in the room; a component
//! shared by all photos and a little noise complete it; the sum is L2-normalized.
//! Text side: the instruction is matched against the scene's object names, synonyms and
//! groups; the matched concepts, a component shared by all texts and a small
//! phrasing-dependent term are summed and normalized.
//!
//! Concept vectors are fixed pseudo-random unit vectors seeded by the concept's name, so a
//! mug is the same mug in every scene. The learner and the controller only ever see the
//! resulting v and q, exactly as they would see CLIP's.

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::{l2_normalize, VisionLanguage, VlmError};
use crate::camera::Frame;
use crate::sim::scene::Scene;

/// Embedding size, as CLIP ViT-B/32's.
pub const ORACLE_DIM: usize = 512;

/// Weights of the oracle's terms (`[vlm.oracle]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OracleConfig {
    pub dim: usize,
    /// Seed of the concept vectors (shared by image and text side).
    pub concept_seed: u64,
    /// Seed of the per-frame image noise.
    pub noise_seed: u64,
    /// Weight of each object's centre-weighted image share.
    pub object_weight: f32,
    /// Width of the centre weighting, as a fraction of the image half-width.
    pub center_sigma: f32,
    /// Weight of the component every photo shares (CLIP's image embeddings are far from
    /// orthogonal to each other).
    pub photo_weight: f32,
    /// Weight of the background (room, desk) share.
    pub background_weight: f32,
    /// Weight of darkness (1 − light).
    pub darkness_weight: f32,
    /// Weight of a person being in the room.
    pub person_weight: f32,
    /// Standard deviation of the per-dimension image noise.
    pub noise_std: f32,
    /// Weight of the component every text shares.
    pub text_weight: f32,
    /// Weight of the phrasing-dependent text term ("Find the O." vs "Where is the O?").
    pub phrasing_weight: f32,
}

impl Default for OracleConfig {
    fn default() -> Self {
        OracleConfig {
            dim: ORACLE_DIM,
            concept_seed: 2023,
            noise_seed: 7,
            object_weight: 5.0,
            center_sigma: 0.45,
            photo_weight: 0.6,
            background_weight: 0.3,
            darkness_weight: 0.5,
            person_weight: 0.2,
            noise_std: 0.005,
            text_weight: 0.5,
            phrasing_weight: 0.15,
        }
    }
}

/// One phrase of the scene's vocabulary and the objects it names.
#[derive(Debug, Clone)]
struct Phrase {
    words: Vec<String>,
    objects: Vec<String>,
}

/// The oracle vision-language model for one scene's vocabulary.
pub struct OracleVlm {
    cfg: OracleConfig,
    phrases: Vec<Phrase>,
    known: Vec<String>,
    concepts: BTreeMap<String, Vec<f32>>,
    rng: ChaCha8Rng,
}

/// Lower-cases, turns punctuation into spaces and splits into words.
fn words(text: &str) -> Vec<String> {
    text.to_lowercase()
        .chars()
        .map(|c| if c.is_alphanumeric() || c == '\'' { c } else { ' ' })
        .collect::<String>()
        .split_whitespace()
        .map(|w| w.trim_matches('\'').to_string())
        .filter(|w| !w.is_empty())
        .collect()
}

/// Verbs of looking: an instruction's verb, never an object ("Watch my monitor" names the
/// monitor, not a watch). A scene phrase made of them alone is ignored.
const LOOK_VERBS: &[&str] =
    &["watch", "watching", "look", "looking", "see", "check", "find", "show", "view", "observe", "spot"];

fn is_look_verb(w: &str) -> bool {
    LOOK_VERBS.contains(&w)
}

/// A crude singular form, enough to let "mugs" find "mug" and "boxes" find "box".
fn singular(w: &str) -> String {
    if w.len() > 4 && w.ends_with("ies") {
        format!("{}y", &w[..w.len() - 3])
    } else if w.len() > 3 && (w.ends_with("xes") || w.ends_with("ches") || w.ends_with("shes")) {
        w[..w.len() - 2].to_string()
    } else if w.len() > 3 && w.ends_with('s') && !w.ends_with("ss") {
        w[..w.len() - 1].to_string()
    } else {
        w.to_string()
    }
}

impl OracleVlm {
    /// Builds the oracle for `scene`'s objects (all of them, whatever the env state).
    pub fn new(scene: &Scene, cfg: OracleConfig) -> Result<OracleVlm, VlmError> {
        if cfg.dim < 16 {
            return Err(VlmError::Model(format!("oracle dim {} is too small (≥ 16)", cfg.dim)));
        }
        let mut phrases = Vec::new();
        let mut groups: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for o in &scene.spec.objects {
            for p in std::iter::once(&o.name).chain(&o.synonyms) {
                let ws = words(p);
                if ws.iter().all(|w| is_look_verb(w)) {
                    continue;
                }
                phrases.push(Phrase { words: ws, objects: vec![o.name.clone()] });
            }
            for g in &o.groups {
                groups.entry(g.clone()).or_default().push(o.name.clone());
            }
        }
        for (g, objects) in groups {
            phrases.push(Phrase { words: words(&g), objects });
        }
        // Longest phrases first, so "tissue box" wins over "box" and "red chair" over "chair".
        phrases.sort_by_key(|p| std::cmp::Reverse(p.words.len()));
        let mut oracle = OracleVlm {
            known: scene.object_names(),
            phrases,
            concepts: BTreeMap::new(),
            rng: ChaCha8Rng::seed_from_u64(cfg.noise_seed),
            cfg,
        };
        for name in oracle.known.clone() {
            oracle.concept(&name);
        }
        Ok(oracle)
    }

    /// The fixed unit vector of a concept, made from its name and the concept seed.
    fn concept(&mut self, name: &str) -> Vec<f32> {
        if let Some(c) = self.concepts.get(name) {
            return c.clone();
        }
        // FNV-1a of the name, mixed with the seed.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ self.cfg.concept_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        for b in name.as_bytes() {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(h);
        let mut v: Vec<f32> = (0..self.cfg.dim).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
        l2_normalize(&mut v);
        self.concepts.insert(name.to_string(), v.clone());
        v
    }

    /// The objects an instruction names, in scene order; an error lists what the scene knows.
    pub fn resolve(&self, text: &str) -> Result<Vec<String>, VlmError> {
        let ws: Vec<String> = words(text);
        let sing: Vec<String> = ws.iter().map(|w| singular(w)).collect();
        // The verbs of looking are taken before any phrase can claim them.
        let mut used: Vec<bool> = ws.iter().map(|w| is_look_verb(w)).collect();
        let mut found: Vec<String> = Vec::new();
        // Exact phrases first (so the group "mugs" beats the object "mug"), then phrases
        // that match up to plural endings.
        for exact_pass in [true, false] {
            for p in &self.phrases {
                let n = p.words.len();
                if n == 0 || n > ws.len() {
                    continue;
                }
                let psing: Vec<String> = p.words.iter().map(|w| singular(w)).collect();
                for start in 0..=ws.len() - n {
                    if used[start..start + n].iter().any(|u| *u) {
                        continue;
                    }
                    let hit = if exact_pass {
                        ws[start..start + n] == p.words[..]
                    } else {
                        sing[start..start + n] == psing[..]
                    };
                    if hit {
                        used[start..start + n].iter_mut().for_each(|u| *u = true);
                        for o in &p.objects {
                            if !found.contains(o) {
                                found.push(o.clone());
                            }
                        }
                    }
                }
            }
        }
        if found.is_empty() {
            return Err(VlmError::UnknownConcept(format!(
                "the instruction \"{text}\" names nothing this scene has; it knows: {}",
                self.known.join(", ")
            )));
        }
        found.sort_by_key(|o| self.known.iter().position(|k| k == o));
        Ok(found)
    }

    fn add(acc: &mut [f32], v: &[f32], w: f32) {
        acc.iter_mut().zip(v).for_each(|(a, b)| *a += w * b);
    }

    fn embed_frame(&mut self, frame: &Frame) -> Result<Vec<f32>, VlmError> {
        let sim = frame.sim.as_ref().ok_or_else(|| {
            VlmError::UnsupportedFrame(
                "the oracle reads the simulator's object map; this frame is from a real camera".into(),
            )
        })?;
        let (w, h) = (sim.width as usize, sim.height as usize);
        let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
        let s2 = 2.0 * (self.cfg.center_sigma * cx).powi(2);
        // Separable centre weight.
        let gx: Vec<f32> = (0..w).map(|x| (-(x as f32 + 0.5 - cx).powi(2) / s2).exp()).collect();
        let gy: Vec<f32> = (0..h).map(|y| (-(y as f32 + 0.5 - cy).powi(2) / s2).exp()).collect();
        let mut weight = vec![0f32; sim.objects.len() + 1];
        for (row, wy) in sim.ids.chunks_exact(w).zip(&gy) {
            for (&id, wx) in row.iter().zip(&gx) {
                weight[id as usize] += wx * wy;
            }
        }
        let n = (w * h) as f32;
        let mut v = self.concept("a photo");
        v.iter_mut().for_each(|x| *x *= self.cfg.photo_weight);
        for (k, name) in sim.objects.iter().enumerate() {
            let wk = weight[k + 1] / n;
            if wk > 0.0 {
                let c = self.concept(name);
                Self::add(&mut v, &c, self.cfg.object_weight * wk);
            }
        }
        let bg_share = sim.ids.iter().filter(|&&i| i == 0).count() as f32 / n;
        let room = self.concept("a room");
        Self::add(&mut v, &room, self.cfg.background_weight * bg_share);
        let dark = self.concept("darkness");
        Self::add(&mut v, &dark, self.cfg.darkness_weight * (1.0 - sim.light).clamp(0.0, 1.0));
        if sim.person {
            let p = self.concept("someone is here");
            Self::add(&mut v, &p, self.cfg.person_weight);
        }
        for x in v.iter_mut() {
            *x += self.cfg.noise_std * self.rng.sample::<f32, _>(StandardNormal);
        }
        l2_normalize(&mut v);
        Ok(v)
    }

    fn embed_text(&mut self, text: &str) -> Result<Vec<f32>, VlmError> {
        let objects = self.resolve(text)?;
        let mut q = vec![0f32; self.cfg.dim];
        for o in &objects {
            let c = self.concept(o);
            Self::add(&mut q, &c, 1.0 / objects.len() as f32);
        }
        let t = self.concept("a text");
        Self::add(&mut q, &t, self.cfg.text_weight);
        // The phrasing term: seeded by the whole normalized sentence, not stored.
        let phrase = words(text).join(" ");
        let p = self.concept(&format!("phrasing: {phrase}"));
        self.concepts.remove(&format!("phrasing: {phrase}"));
        Self::add(&mut q, &p, self.cfg.phrasing_weight);
        l2_normalize(&mut q);
        Ok(q)
    }
}

impl VisionLanguage for OracleVlm {
    fn name(&self) -> String {
        "oracle".into()
    }
    fn dim(&self) -> usize {
        self.cfg.dim
    }
    fn embed_images(&mut self, frames: &[&Frame]) -> Result<Vec<Vec<f32>>, VlmError> {
        frames.iter().map(|f| self.embed_frame(f)).collect()
    }
    fn embed_texts(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, VlmError> {
        texts.iter().map(|t| self.embed_text(t)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_and_plurals() {
        assert_eq!(words("Where is the Mug?"), ["where", "is", "the", "mug"]);
        assert_eq!(singular("mugs"), "mug");
        assert_eq!(singular("boxes"), "box");
        assert_eq!(singular("glass"), "glass");
    }
}
