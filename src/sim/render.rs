//! The simulated camera's renderer: a pinhole camera inside a box room, a desk, and
//! objects shown as real pictures (upright cut-outs facing the arm, or lying flat).
//!
//! Two passes per frame: every pixel's ray first meets the room and the desk (closed-form
//! slab tests), then each object is rasterised over its projected bounding box with a
//! depth test. It produces the RGB image and a per-pixel object-id map.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::scene::{EnvState, Orientation, Scene};
use crate::kinematics::CameraPose;

/// Image size and field of view of the simulated camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, degrees (typical USB webcams: 60–70°).
    pub hfov_deg: f64,
}

impl Default for Intrinsics {
    fn default() -> Self {
        Intrinsics { width: 224, height: 224, hfov_deg: 60.0 }
    }
}

impl Intrinsics {
    pub fn validate(&self) -> Result<(), String> {
        if !(8..=4096).contains(&self.width) || !(8..=4096).contains(&self.height) {
            return Err(format!("sim camera size {}×{} must be within 8–4096 pixels", self.width, self.height));
        }
        if !(self.hfov_deg > 5.0 && self.hfov_deg < 150.0) {
            return Err(format!("sim camera hfov_deg {} must be within (5, 150)", self.hfov_deg));
        }
        Ok(())
    }
    /// Focal length in pixels.
    pub fn focal_px(&self) -> f64 {
        (self.width as f64 / 2.0) / (self.hfov_deg.to_radians() / 2.0).tan()
    }
}

type V3 = [f32; 3];

#[inline(always)]
fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline(always)]
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline(always)]
fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
fn normalize(a: V3) -> V3 {
    let n = dot(a, a).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}
fn v3(p: nalgebra::Vector3<f64>) -> V3 {
    [p.x as f32, p.y as f32, p.z as f32]
}

/// What one frame shows.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub image: RgbImage,
    /// Per pixel: 0 = background, k + 1 = scene object k (index into the scene's objects).
    pub ids: Vec<u16>,
}

/// Renders frames of one size; holds the per-pixel ray table and a noise table.
#[derive(Debug, Clone)]
pub struct Renderer {
    intr: Intrinsics,
    /// Camera-frame ray directions (x right, y down, z forward = 1), row-major.
    rays: Vec<[f32; 2]>,
    /// Standard-normal samples for sensor noise.
    noise: Vec<f32>,
    /// `noise` scaled by the last frame's σ, as integers.
    noise_i16: Vec<i16>,
    noise_i16_sigma: f32,
    frame: u64,
}

const NOISE_LEN: usize = 1 << 16;

impl Renderer {
    pub fn new(intr: Intrinsics) -> Renderer {
        let f = intr.focal_px();
        let (w, h) = (intr.width as usize, intr.height as usize);
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let mut rays = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                rays.push([((u as f64 + 0.5 - cx) / f) as f32, ((v as f64 + 0.5 - cy) / f) as f32]);
            }
        }
        // A fixed table of normal deviates (Box–Muller on a fixed LCG); each frame reads
        // it from a different offset.
        let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let mut noise = Vec::with_capacity(NOISE_LEN);
        while noise.len() < NOISE_LEN {
            let (a, b) = (next(), next());
            let r = (-2.0 * a.ln()).sqrt();
            noise.push((r * (std::f64::consts::TAU * b).cos()) as f32);
            noise.push((r * (std::f64::consts::TAU * b).sin()) as f32);
        }
        Renderer { intr, rays, noise, noise_i16: Vec::new(), noise_i16_sigma: f32::NAN, frame: 0 }
    }

    pub fn intrinsics(&self) -> Intrinsics {
        self.intr
    }

    /// Renders what a camera at `pose` sees of `scene` in state `env`. `noise_seed` picks
    /// the sensor noise (the same seed gives the same image).
    pub fn render(&mut self, scene: &Scene, env: &EnvState, pose: &CameraPose, noise_seed: u64) -> Rendered {
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        let o = v3(pose.position.coords);
        let fwd = v3(pose.forward);
        let up = v3(pose.up);
        let right = cross(fwd, up);
        let down = [-up[0], -up[1], -up[2]];
        let world = |r: [f32; 2]| -> V3 {
            [
                fwd[0] + r[0] * right[0] + r[1] * down[0],
                fwd[1] + r[0] * right[1] + r[1] * down[1],
                fwd[2] + r[0] * right[2] + r[1] * down[2],
            ]
        };

        // Light: brightness, and a warmer tint as the room gets dark (lamps, not sky).
        let light = env.light.max(0.0);
        let warm = ((1.0 - light) / 0.7).clamp(0.0, 1.0);
        let tint = [light, light * (1.0 - 0.1 * warm), light * (1.0 - 0.25 * warm)];

        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![f32::INFINITY; w * h];
        let mut ids = vec![0u16; w * h];

        let room = &scene.spec.room;
        let bmin = room.bounds.min.map(|x| x as f32);
        let bmax = room.bounds.max.map(|x| x as f32);
        let dmin = scene.spec.desk.bounds.min.map(|x| x as f32);
        let dmax = scene.spec.desk.bounds.max.map(|x| x as f32);
        let shade_col = |c: [u8; 3], s: f32| -> [f32; 3] { [c[0] as f32 * s, c[1] as f32 * s, c[2] as f32 * s] };
        let wall = [
            shade_col(room.wall_colors[0], 0.95),
            shade_col(room.wall_colors[1], 0.85),
            shade_col(room.wall_colors[2], 0.9),
            shade_col(room.wall_colors[3], 0.8),
        ];
        let floor = shade_col(room.floor_color, 0.75);
        let ceiling = shade_col(room.ceiling_color, 1.0);
        let desk_top = shade_col(scene.spec.desk.color, 1.0);
        let desk_side = shade_col(scene.spec.desk.color, 0.7);

        // Pass 1: room and desk.
        for (i, r) in self.rays.iter().enumerate() {
            let d = world(*r);
            let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
            let tx = if d[0] > 0.0 { (bmax[0] - o[0]) * inv[0] } else { (bmin[0] - o[0]) * inv[0] };
            let ty = if d[1] > 0.0 { (bmax[1] - o[1]) * inv[1] } else { (bmin[1] - o[1]) * inv[1] };
            let tz = if d[2] > 0.0 { (bmax[2] - o[2]) * inv[2] } else { (bmin[2] - o[2]) * inv[2] };
            let (t, mut col) = if tz <= tx && tz <= ty {
                let p = [o[0] + tz * d[0], o[1] + tz * d[1]];
                if d[2] > 0.0 {
                    (tz, ceiling)
                } else {
                    // Floor tiles, 400 mm.
                    // In floats, so that a ray grazing the floor (a huge hit point) cannot overflow.
                    let odd = (((p[0] / 400.0).floor() + (p[1] / 400.0).floor()) as i64) & 1;
                    let s = if odd == 1 { 0.85 } else { 1.0 };
                    (tz, [floor[0] * s, floor[1] * s, floor[2] * s])
                }
            } else if tx <= ty {
                (tx, if d[0] > 0.0 { wall[0] } else { wall[1] })
            } else {
                (ty, if d[1] > 0.0 { wall[2] } else { wall[3] })
            };
            // Skirting board: a darker band near the floor.
            let z = o[2] + t * d[2];
            if z < bmin[2] + 100.0 && z > bmin[2] + 0.5 {
                col = [col[0] * 0.6, col[1] * 0.6, col[2] * 0.6];
            }
            let mut t_best = t;
            // Desk: slab test.
            let (mut t0, mut t1) = (0.0f32, t);
            let mut face = 2usize;
            for a in 0..3 {
                let mut ta = (dmin[a] - o[a]) * inv[a];
                let mut tb = (dmax[a] - o[a]) * inv[a];
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                }
                if ta > t0 {
                    t0 = ta;
                    face = a;
                }
                t1 = t1.min(tb);
            }
            if t0 < t1 && t0 > 0.0 {
                t_best = t0;
                col = if face == 2 {
                    // Wood grain along x.
                    let p = o[0] + t0 * d[0];
                    let g = 0.93 + 0.07 * (p * 0.07).sin() * (p * 0.013).cos();
                    [desk_top[0] * g, desk_top[1] * g, desk_top[2] * g]
                } else {
                    desk_side
                };
            }
            depth[i] = t_best;
            rgb[3 * i] = (col[0] * tint[0]).min(255.0) as u8;
            rgb[3 * i + 1] = (col[1] * tint[1]).min(255.0) as u8;
            rgb[3 * i + 2] = (col[2] * tint[2]).min(255.0) as u8;
        }

        // Pass 2: objects over their projected bounding boxes.
        let f = self.intr.focal_px() as f32;
        let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
        for placed in &env.objects {
            let spec = &scene.spec.objects[placed.index];
            let tex = &scene.textures[placed.index];
            let c = v3(placed.center.coords);
            let toward = normalize([-c[0], -c[1], 0.0]);
            let away = [-toward[0], -toward[1], 0.0];
            let zup = [0.0, 0.0, 1.0];
            // n: plane normal; e1: texture right; e2: texture up.
            let (n, e1, e2) = match spec.orientation {
                Orientation::Upright => (toward, cross(away, zup), zup),
                Orientation::Flat => (zup, cross(away, zup), away),
            };
            let (hw, hh) = (spec.size[0] as f32 / 2.0, spec.size[1] as f32 / 2.0);
            // Project the corners to find the pixel box.
            let mut umin = f32::INFINITY;
            let mut umax = f32::NEG_INFINITY;
            let mut vmin = f32::INFINITY;
            let mut vmax = f32::NEG_INFINITY;
            let mut behind = false;
            for (sa, sb) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                let p = [
                    c[0] + sa * hw * e1[0] + sb * hh * e2[0],
                    c[1] + sa * hw * e1[1] + sb * hh * e2[1],
                    c[2] + sa * hw * e1[2] + sb * hh * e2[2],
                ];
                let q = sub(p, o);
                let zc = dot(q, fwd);
                if zc < 1.0 {
                    behind = true;
                    break;
                }
                let u = cx + f * dot(q, right) / zc;
                let v = cy + f * dot(q, down) / zc;
                umin = umin.min(u);
                umax = umax.max(u);
                vmin = vmin.min(v);
                vmax = vmax.max(v);
            }
            let (u0, u1, v0, v1) = if behind {
                (0, w, 0, h)
            } else {
                if umax < 0.0 || vmax < 0.0 || umin >= w as f32 || vmin >= h as f32 {
                    continue;
                }
                (
                    umin.max(0.0) as usize,
                    (umax.ceil().clamp(0.0, w as f32) as usize + 1).min(w),
                    vmin.max(0.0) as usize,
                    (vmax.ceil().clamp(0.0, h as f32) as usize + 1).min(h),
                )
            };
            // Along a pixel row everything is linear in the ray's image coordinates
            // (rx, ry): d = fwd + rx·right + ry·down. So the plane's denominator n·d and the
            // texture coordinates' numerators are three affine forms, and each pixel costs
            // one division.
            let num = dot(n, sub(c, o));
            let oc = sub(o, c);
            let (oc1, oc2) = (dot(oc, e1), dot(oc, e2));
            let lin = |a: V3| (dot(a, fwd), dot(a, right), dot(a, down));
            let (n0, nr, nd) = lin(n);
            let (a0, ar, ad) = lin(e1);
            let (b0, br, bd) = lin(e2);
            let (tw, th) = (tex.width() as f32, tex.height() as f32);
            let (tw_u, th_u) = (tex.width(), tex.height());
            let texels = tex.as_raw();
            let tint_o = spec.tint;
            let id = placed.index as u16 + 1;
            let (inv_w, inv_h) = (1.0 / (2.0 * hw), 1.0 / (2.0 * hh));
            for v in v0..v1 {
                for u in u0..u1 {
                    let i = v * w + u;
                    let [rx, ry] = self.rays[i];
                    let den = n0 + rx * nr + ry * nd;
                    if den.abs() < 1e-6 {
                        continue;
                    }
                    let t = num / den;
                    if t <= 0.0 || t >= depth[i] {
                        continue;
                    }
                    let s = 0.5 + (oc1 + t * (a0 + rx * ar + ry * ad)) * inv_w;
                    let r = 0.5 - (oc2 + t * (b0 + rx * br + ry * bd)) * inv_h;
                    if !(0.0..1.0).contains(&s) || !(0.0..1.0).contains(&r) {
                        continue;
                    }
                    let (tx, ty) = (((s * tw) as u32).min(tw_u - 1), ((r * th) as u32).min(th_u - 1));
                    let k = 4 * (ty * tw_u + tx) as usize;
                    let px = &texels[k..k + 4];
                    if px[3] < 128 {
                        continue;
                    }
                    depth[i] = t;
                    ids[i] = id;
                    for k in 0..3 {
                        rgb[3 * i + k] = (px[k] as f32 * tint_o[k] * tint[k]).min(255.0) as u8;
                    }
                }
            }
        }

        // Sensor noise: stronger when the room is dark (the webcam raises its gain).
        let sigma = 2.0 + 6.0 * (1.0 - light).clamp(0.0, 1.0);
        if self.noise_i16_sigma != sigma {
            self.noise_i16 = self.noise.iter().map(|n| (sigma * n).round().clamp(-255.0, 255.0) as i16).collect();
            self.noise_i16_sigma = sigma;
        }
        // Chunks of 1024 bytes each read an aligned block of the table chosen by the seed.
        let table = &self.noise_i16;
        let blocks = NOISE_LEN / 1024;
        let mut mix = noise_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        for chunk in rgb.chunks_mut(1024) {
            mix ^= mix >> 29;
            mix = mix.wrapping_mul(0xBF58_476D_1CE4_E5B9);
            let k = ((mix >> 40) as usize % blocks) * 1024;
            let n = chunk.len();
            for (b, z) in chunk.iter_mut().zip(&table[k..k + n]) {
                *b = (*b as i16 + z).clamp(0, 255) as u8;
            }
        }
        self.frame += 1;
        Rendered { image: RgbImage::from_raw(w as u32, h as u32, rgb).expect("buffer size matches"), ids }
    }
}
