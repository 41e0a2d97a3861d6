//! MyCobot 280 kinematics: forward kinematics from the standard DH table, the camera
//! pose from a configurable mount, and gravity-compensation torques.
//!
//! Units: millimetres for lengths, radians inside this module (degrees at the edges,
//! where the functions say so), kilograms, newton-metres for torques.
//! DH table and masses: `shared/docs/mycobot-280.md` (pymycobot 4.0.7, Elephant Robotics'
//! docs, the community URDF automaticaddison/mycobot_ros2).

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Standard gravity, m/s².
pub const GRAVITY: f64 = 9.80665;

/// One row of a standard Denavit–Hartenberg table (mm, rad).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DhRow {
    pub d: f64,
    pub a: f64,
    pub alpha: f64,
    pub theta_offset: f64,
}

impl DhRow {
    /// Transform from frame i−1 to frame i for joint angle `theta` (rad):
    /// Rz(θ + offset) · Tz(d) · Tx(a) · Rx(α).
    pub fn transform(&self, theta: f64) -> Isometry3<f64> {
        let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta + self.theta_offset);
        let rx = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), self.alpha);
        let t = rz * Vector3::new(self.a, 0.0, self.d);
        Isometry3::from_parts(Translation3::from(t), rz * rx)
    }
}

/// MyCobot 280's DH table (mm, rad).
pub fn mycobot_280_dh() -> [DhRow; 6] {
    use std::f64::consts::FRAC_PI_2;
    let row = |d, a, alpha, theta_offset| DhRow { d, a, alpha, theta_offset };
    [
        row(131.22, 0.0, FRAC_PI_2, 0.0),
        row(0.0, -110.4, 0.0, -FRAC_PI_2),
        row(0.0, -96.0, 0.0, 0.0),
        row(63.4, 0.0, FRAC_PI_2, -FRAC_PI_2),
        row(75.05, 0.0, -FRAC_PI_2, FRAC_PI_2),
        row(45.6, 0.0, 0.0, 0.0),
    ]
}

/// Mass model of the arm for gravity compensation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MassModel {
    /// Mass of link k (moved by joint k), kg; the flange's mass is added to link 6.
    pub link_mass_kg: [f64; 6],
    /// Centre of mass of link k in DH frame k, mm. Default: halfway back along the link,
    /// i.e. midway between the origins of frames k−1 and k (the community URDF puts
    /// every centre of mass at a link origin, which would give its own joint no load).
    pub link_com_mm: [[f64; 3]; 6],
    /// Camera mass (webcam + bracket), kg, carried by the last link at the camera's position.
    pub camera_mass_kg: f64,
    /// Extra payload at the camera position, kg (a body-state knob).
    pub payload_kg: f64,
}

impl Default for MassModel {
    fn default() -> Self {
        let dh = mycobot_280_dh();
        let mut com = [[0.0; 3]; 6];
        for (k, row) in dh.iter().enumerate() {
            // Origin of frame k−1 expressed in frame k is −Rx(α)ᵀ·(a, 0, d) rotated back;
            // halfway back along the link: −0.5·(a, d·sinα, d·cosα) in frame k.
            let (s, c) = row.alpha.sin_cos();
            com[k] = [-0.5 * row.a, -0.5 * row.d * s, -0.5 * row.d * c];
        }
        MassModel {
            link_mass_kg: [0.12, 0.19, 0.16, 0.124, 0.11, 0.0739 + 0.035],
            link_com_mm: com,
            camera_mass_kg: 0.06,
            payload_kg: 0.0,
        }
    }
}

/// Where the camera sits on the flange, and where it looks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraMount {
    /// Offset of the optical centre from the flange origin, in the flange frame, mm
    /// (flange −y is image up: the default sits the webcam 30 mm above the tool axis,
    /// 20 mm out).
    pub offset_mm: [f64; 3],
    /// Mount pitch, degrees. At 0 the camera looks along the flange's tool axis (z), which
    /// is horizontal and points away from the base when the arm stands upright; positive
    /// pitch tilts it toward image-down (the paper's body state B1 = 30°).
    pub pitch_deg: f64,
}

impl Default for CameraMount {
    fn default() -> Self {
        CameraMount { offset_mm: [0.0, -30.0, 20.0], pitch_deg: 0.0 }
    }
}

/// A camera pose: optical centre and unit axes (forward = optical axis, up = image up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    pub position: Point3<f64>,
    pub forward: Vector3<f64>,
    pub up: Vector3<f64>,
}

impl CameraPose {
    /// Image right direction (forward × up).
    pub fn right(&self) -> Vector3<f64> {
        self.forward.cross(&self.up)
    }

    /// Distance (mm) from `point` to the camera's line of sight, the half-line from the
    /// optical centre along the optical axis (points behind the camera measure to the centre).
    pub fn line_of_sight_distance(&self, point: &Point3<f64>) -> f64 {
        let d = point - self.position;
        let along = d.dot(&self.forward).max(0.0);
        (d - self.forward * along).norm()
    }
}

/// Kinematic and mass model of one arm.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmModel {
    pub dh: [DhRow; 6],
    pub masses: MassModel,
    pub mount: CameraMount,
}

impl Default for ArmModel {
    fn default() -> Self {
        ArmModel { dh: mycobot_280_dh(), masses: MassModel::default(), mount: CameraMount::default() }
    }
}

/// Converts six joint angles in degrees to radians.
pub fn deg6_to_rad(deg: &[f64; 6]) -> [f64; 6] {
    deg.map(f64::to_radians)
}

impl ArmModel {
    /// Frames 0..=6 (base, then after each joint) for joint angles in radians.
    pub fn frames(&self, q: &[f64; 6]) -> [Isometry3<f64>; 7] {
        let mut out = [Isometry3::identity(); 7];
        for k in 0..6 {
            out[k + 1] = out[k] * self.dh[k].transform(q[k]);
        }
        out
    }

    /// Flange pose for joint angles in radians.
    pub fn flange(&self, q: &[f64; 6]) -> Isometry3<f64> {
        self.frames(q)[6]
    }

    /// Camera mount transform in the flange frame. The camera frame follows the
    /// computer-vision convention (z = optical axis, y = image down); at pitch 0 it is
    /// aligned with the flange: the tool axis (flange z) is the optical axis, which is
    /// horizontal and points away from the base when the arm stands upright, with image
    /// up = base up (see tests).
    fn mount_transform(&self) -> Isometry3<f64> {
        // Positive pitch tilts the optical axis toward image-down: Rx(−pitch).
        let pitch = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -self.mount.pitch_deg.to_radians());
        let o = self.mount.offset_mm;
        Isometry3::from_parts(Translation3::new(o[0], o[1], o[2]), pitch)
    }

    /// Camera pose for joint angles in radians.
    pub fn camera(&self, q: &[f64; 6]) -> CameraPose {
        let t = self.flange(q) * self.mount_transform();
        CameraPose {
            position: Point3::from(t.translation.vector),
            forward: t.rotation * Vector3::z(),
            up: t.rotation * -Vector3::y(),
        }
    }

    /// Centres of mass (mm, base frame) and masses (kg) of every body the joints carry:
    /// links 1–6, then the camera plus payload.
    fn mass_points(&self, frames: &[Isometry3<f64>; 7]) -> [(Point3<f64>, f64); 7] {
        let mut pts = [(Point3::origin(), 0.0); 7];
        for k in 0..6 {
            let c = self.masses.link_com_mm[k];
            pts[k] = (frames[k + 1] * Point3::new(c[0], c[1], c[2]), self.masses.link_mass_kg[k]);
        }
        let cam = frames[6] * self.mount_transform() * Point3::origin();
        pts[6] = (cam, self.masses.camera_mass_kg + self.masses.payload_kg);
        pts
    }

    /// Gravitational potential energy (J) for joint angles in radians.
    pub fn potential_energy(&self, q: &[f64; 6]) -> f64 {
        let frames = self.frames(q);
        self.mass_points(&frames).iter().map(|(p, m)| m * GRAVITY * p.z * 1e-3).sum()
    }

    /// Gravity-compensation torques (N·m) of joints 1–4: the torque each joint must
    /// supply to hold the arm still, τ = ∂V/∂θ. Joint 1 is vertical, so τ₁ = 0.
    pub fn gravity_torques(&self, q: &[f64; 6]) -> [f64; 4] {
        let t = self.gravity_torques6(q);
        [t[0], t[1], t[2], t[3]]
    }

    /// Gravity-compensation torques of all six joints (N·m).
    pub fn gravity_torques6(&self, q: &[f64; 6]) -> [f64; 6] {
        let frames = self.frames(q);
        let pts = self.mass_points(&frames);
        let mut tau = [0.0; 6];
        for (j, t) in tau.iter_mut().enumerate() {
            // Joint j+1 turns about z of frame j through its origin; bodies k ≥ j move.
            let axis = frames[j].rotation * Vector3::z();
            let origin = Point3::from(frames[j].translation.vector);
            let mut sum = 0.0;
            for (k, (p, m)) in pts.iter().enumerate() {
                // Body k (0-based link index, 6 = camera) moves with joint j+1 iff k ≥ j.
                if k >= j {
                    let dp = axis.cross(&(p - origin)); // ∂p/∂θ (mm/rad)
                    sum += m * GRAVITY * dp.z * 1e-3;
                }
            }
            *t = sum;
        }
        tau
    }

    /// Joints 1–4 (degrees) that turn the camera's view from `joints` (all six, degrees)
    /// by `right_deg` toward the picture's right and `up_deg` toward its top, joints 5 and
    /// 6 held. The target view direction is the present optical axis turned about the
    /// camera's own up axis (left/right), then about its right axis (up/down), so "left"
    /// is left in the picture whatever the arm's pose or the mount's pitch; the joints are
    /// found by damped Gauss–Newton on the optical axis, with a light weight on keeping
    /// image-up where the turn puts it (the arm has no roll joint among 1–4). Not clamped.
    pub fn turned_view(&self, joints: &[f64; 6], right_deg: f64, up_deg: f64) -> [f64; 4] {
        self.aimed_view(joints, right_deg, up_deg, None)
    }

    /// As [`ArmModel::turned_view`], but aiming the optical axis through the point
    /// `distance_mm` away along the turned direction as seen from the present camera. The
    /// joints do not turn about the camera's optical centre, so a near point seen at an
    /// angle needs less turn than its angle (parallax). The joints stay near where they
    /// are (a light weight on their change). `None`: a point far away, [`turned_view`].
    pub fn aimed_view(&self, joints: &[f64; 6], right_deg: f64, up_deg: f64, distance_mm: Option<f64>) -> [f64; 4] {
        let q0 = deg6_to_rad(joints);
        let c0 = self.camera(&q0);
        let yaw = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(c0.up), -right_deg.to_radians());
        let pitch = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(c0.right()), up_deg.to_radians());
        let turn = pitch * yaw;
        let (f_turned, u_goal) = (turn * c0.forward, turn * c0.up);
        let target = distance_mm.filter(|d| d.is_finite() && *d > 0.0).map(|d| c0.position + f_turned * d);
        const UP_WEIGHT: f64 = 0.2;
        // Joint 1 (the base) turns freely; the others are held near where they are.
        let stay = if target.is_some() { [0.02, 0.3, 0.3, 0.3] } else { [0.0; 4] };
        let residual = |q: &[f64; 6]| -> nalgebra::SVector<f64, 10> {
            let c = self.camera(q);
            let f_goal = target.map_or(f_turned, |p| (p - c.position).normalize());
            let (df, du) = (c.forward - f_goal, (c.up - u_goal) * UP_WEIGHT);
            let dq = |j: usize| (q[j] - q0[j]) * stay[j];
            nalgebra::SVector::<f64, 10>::from_column_slice(&[
                df.x,
                df.y,
                df.z,
                du.x,
                du.y,
                du.z,
                dq(0),
                dq(1),
                dq(2),
                dq(3),
            ])
        };
        let mut q = q0;
        for _ in 0..30 {
            let r = residual(&q);
            let mut jac = nalgebra::SMatrix::<f64, 10, 4>::zeros();
            const H: f64 = 1e-6;
            for j in 0..4 {
                let mut qh = q;
                qh[j] += H;
                jac.set_column(j, &((residual(&qh) - r) / H));
            }
            let lhs = jac.transpose() * jac + nalgebra::Matrix4::identity() * 1e-6;
            let Some(step) = lhs.lu().solve(&(jac.transpose() * r)) else { break };
            for j in 0..4 {
                q[j] -= step[j];
            }
            if step.norm() < 1e-9 {
                break;
            }
        }
        [q[0], q[1], q[2], q[3]].map(f64::to_degrees)
    }
}

/// One view of a coverage set ([`ArmModel::coverage_views`]): joints 1–4 and where the
/// optical axis points, degrees (azimuth about the base's z from +x, elevation above the
/// horizontal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoverageView {
    pub u: [f64; 4],
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
}

/// The angle between two optical axes given as azimuth and elevation, degrees.
pub fn axis_angle_deg(a: (f64, f64), b: (f64, f64)) -> f64 {
    let v = |(az, el): (f64, f64)| {
        let (az, el) = (az.to_radians(), el.to_radians());
        Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin())
    };
    v(a).dot(&v(b)).clamp(-1.0, 1.0).acos().to_degrees()
}

impl ArmModel {
    /// Azimuth and elevation of the optical axis at joints 1–4 (`hold`: joints 5 and 6),
    /// degrees.
    pub fn axis_direction(&self, u: &[f64; 4], hold: [f64; 2]) -> (f64, f64) {
        let c = self.camera(&deg6_to_rad(&[u[0], u[1], u[2], u[3], hold[0], hold[1]]));
        (c.forward.y.atan2(c.forward.x).to_degrees(), c.forward.z.clamp(-1.0, 1.0).asin().to_degrees())
    }

    /// A set of views that covers what the camera can see within the working `ranges` of
    /// joints 1–4 (min, max; degrees), with joints 5 and 6 at `hold`, for a camera whose
    /// field of view is `fov_deg` (horizontal, vertical), neighbouring views overlapping
    /// by the share `overlap` of it. Rows of elevation span the elevations the optical
    /// axis reaches (joints 2–4 searched on a grid, joint 1 at 0: the row's joints are
    /// the grid point nearest its elevation, the least bent of equals), at most a vertical
    /// field of view (less the overlap) apart; along each row, joint 1 steps across its
    /// range by the horizontal field of view (less the overlap) at every elevation. (The
    /// camera orbits joint 1's axis, a few hundred millimetres off it: what a view shows of
    /// the surfaces around the arm spans about one field of view of joint 1's turn whether
    /// it looks ahead or down. Steps widened as 1/cos(elevation), as on a sphere seen from
    /// its centre, left things near the base between the views: docs/results.md.) Rows
    /// from the lowest up, each from joint 1's minimum.
    pub fn coverage_views(
        &self,
        ranges: &[(f64, f64); 4],
        hold: [f64; 2],
        fov_deg: [f64; 2],
        overlap: f64,
    ) -> Vec<CoverageView> {
        let keep = (1.0 - overlap).clamp(0.1, 1.0);
        let grid = |(lo, hi): (f64, f64), n: usize| -> Vec<f64> {
            if hi - lo <= 1e-9 {
                vec![lo]
            } else {
                (0..n).map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64).collect()
            }
        };
        // Joints 2–4 on a grid, joint 1 at 0 (or the nearest it may be).
        let j1 = 0.0f64.clamp(ranges[0].0, ranges[0].1);
        let mut poses: Vec<([f64; 3], f64, f64)> = Vec::new();
        for a in grid(ranges[1], 19) {
            for b in grid(ranges[2], 7) {
                for c in grid(ranges[3], 7) {
                    let (az, el) = self.axis_direction(&[j1, a, b, c], hold);
                    poses.push(([a, b, c], az - j1, el));
                }
            }
        }
        let (lo, hi) = poses.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| (l.min(p.2), h.max(p.2)));
        let step = fov_deg[1] * keep;
        // Rows less than a step apart: an exact multiple of the step gets one row more
        // (at the default limits and a 60° camera, 5 rows 34° apart rather than 4 at 45°,
        // whose gaps left objects on the desk at the frames' edges: docs/results.md).
        let rows = if hi - lo <= 1e-6 { 1 } else { ((hi - lo) / step + 1e-6).ceil() as usize + 1 };
        let mut out = Vec::new();
        for r in 0..rows {
            let el = if rows == 1 { (lo + hi) / 2.0 } else { lo + (hi - lo) * r as f64 / (rows - 1) as f64 };
            let bend = |p: &[f64; 3]| p.iter().map(|x| x.abs()).sum::<f64>();
            let best = poses
                .iter()
                .min_by(|x, y| {
                    let (dx, dy) = ((x.2 - el).abs(), (y.2 - el).abs());
                    if (dx - dy).abs() > 1e-6 {
                        dx.total_cmp(&dy)
                    } else {
                        bend(&x.0).total_cmp(&bend(&y.0))
                    }
                })
                .expect("a grid point");
            let az_step = (fov_deg[0] * keep).min(360.0);
            let (a0, a1) = ranges[0];
            let n = if a1 - a0 <= 1e-6 { 1 } else { ((a1 - a0) / az_step).ceil() as usize + 1 };
            // A full turn needs no view at both ends when they look the same way.
            let n = if a1 - a0 >= 360.0 - 1e-6 { (n - 1).max(1) } else { n };
            for k in 0..n {
                let a = if n == 1 { (a0 + a1) / 2.0 } else { a0 + (a1 - a0) * k as f64 / (n - 1) as f64 };
                let u = [a, best.0[0], best.0[1], best.0[2]];
                let (azimuth_deg, elevation_deg) = self.axis_direction(&u, hold);
                out.push(CoverageView { u, azimuth_deg, elevation_deg });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Aimed at a distance, the new optical axis passes through the point that far along
    /// the turned direction as the camera saw it (not parallel to it), and the base turns
    /// less than the angle for a near point.
    #[test]
    fn aimed_view_passes_through_the_point_at_its_distance() {
        for pitch in [0.0, 30.0] {
            let m = ArmModel { mount: CameraMount { pitch_deg: pitch, ..CameraMount::default() }, ..model() };
            let joints = [20.0, -30.0, -10.0, -10.0, 0.0, 0.0];
            let c0 = m.camera(&deg6_to_rad(&joints));
            for (right, up) in [(15.0, 0.0), (-10.0, 5.0), (0.0, -8.0)] {
                let yaw =
                    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(c0.up), -f64::to_radians(right));
                let tilt =
                    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(c0.right()), f64::to_radians(up));
                let p = c0.position + (tilt * yaw * c0.forward) * 400.0;
                let u = m.aimed_view(&joints, right, up, Some(400.0));
                let c = m.camera(&deg6_to_rad(&[u[0], u[1], u[2], u[3], 0.0, 0.0]));
                let off = (p - c.position) - c.forward * (p - c.position).dot(&c.forward);
                // Within 10 mm (1.4° at 400 mm): the joints are held near where they were.
                assert!(
                    off.norm() < 10.0,
                    "{pitch}° ({right}, {up}): the axis passes {:.1} mm from the point",
                    off.norm()
                );
                let far = m.turned_view(&joints, right, up);
                if right != 0.0 {
                    assert!(
                        (u[0] - joints[0]).abs() < (far[0] - joints[0]).abs(),
                        "{pitch}° ({right}, {up}): {u:?} vs {far:?}"
                    );
                }
            }
        }
    }

    /// A turn to the right moves the optical axis toward the camera's right by the angle
    /// asked, at the home pose and at a bent one, with the camera pitched 30° too.
    #[test]
    fn turned_view_turns_the_optical_axis_by_the_angle_asked() {
        for pitch in [0.0, 30.0] {
            let m = ArmModel { mount: CameraMount { pitch_deg: pitch, ..CameraMount::default() }, ..model() };
            for joints in [[0.0; 6], [20.0, -30.0, 40.0, 10.0, 0.0, 0.0], [-60.0, 20.0, -50.0, 30.0, 0.0, 0.0]] {
                let c0 = m.camera(&deg6_to_rad(&joints));
                for (right, up) in [(10.0, 0.0), (-10.0, 0.0), (0.0, 10.0), (0.0, -5.0), (20.0, 0.0)] {
                    let u = m.turned_view(&joints, right, up);
                    let q = deg6_to_rad(&[u[0], u[1], u[2], u[3], joints[4], joints[5]]);
                    let f = m.camera(&q).forward;
                    let along = |v: Vector3<f64>| f.dot(&v).asin().to_degrees();
                    let (r, t) = (along(c0.right()), along(c0.up));
                    assert!(
                        (r - right).abs() < 1.0 && (t - up).abs() < 1.0,
                        "{pitch}° {joints:?} ({right}, {up}): {r:.2}, {t:.2}"
                    );
                }
            }
        }
    }

    fn model() -> ArmModel {
        ArmModel::default()
    }

    #[test]
    fn fk_at_zero_matches_pymycobot() {
        let p = model().flange(&[0.0; 6]).translation.vector;
        assert!((p.x - 45.6).abs() < 1e-6, "{p}");
        assert!((p.y + 63.4).abs() < 1e-6, "{p}");
        assert!((p.z - 412.67).abs() < 1e-6, "{p}");
    }

    #[test]
    fn camera_looks_horizontally_when_upright_and_down_with_pitch() {
        let mut m = model();
        let c = m.camera(&[0.0; 6]);
        assert!(c.forward.z.abs() < 1e-9, "forward {}", c.forward);
        assert!((c.up.z - 1.0).abs() < 1e-9, "up {}", c.up);
        m.mount.pitch_deg = 30.0;
        let c = m.camera(&[0.0; 6]);
        assert!((c.forward.z + 0.5).abs() < 1e-9, "forward {}", c.forward);
    }

    #[test]
    fn tau1_is_always_zero() {
        let m = model();
        for i in 0..50 {
            let f = i as f64;
            let q = [f * 0.3, (f * 0.7).sin(), (f * 1.3).cos() - 0.5, (f * 0.2).sin(), f, -f];
            assert!(m.gravity_torques(&q)[0].abs() < 1e-9);
        }
    }

    #[test]
    fn tau_is_the_derivative_of_potential_energy() {
        let m = model();
        let h = 1e-6;
        for i in 0..20 {
            let f = i as f64;
            let q = [
                f * 0.31,
                (f * 0.7).sin() * 0.8,
                -(f * 1.3).cos().abs() * 0.4,
                -(f * 0.2).sin().abs() * 0.4,
                0.1 * f,
                0.0,
            ];
            let tau = m.gravity_torques6(&q);
            for j in 0..6 {
                let (mut a, mut b) = (q, q);
                a[j] += h;
                b[j] -= h;
                let fd = (m.potential_energy(&a) - m.potential_energy(&b)) / (2.0 * h);
                assert!((fd - tau[j]).abs() < 1e-6, "joint {} fd {fd} tau {}", j + 1, tau[j]);
            }
        }
    }

    #[test]
    fn tau_changes_sign_when_the_arm_leans_the_other_way() {
        let m = model();
        let lean = |deg: f64| m.gravity_torques(&[0.0, deg.to_radians(), 0.0, 0.0, 0.0, 0.0]);
        let (a, b) = (lean(30.0), lean(-30.0));
        assert!(a[1] * b[1] < 0.0, "{a:?} {b:?}");
        assert!(a[1].abs() > 0.1, "torque at 30° lean should be substantial: {a:?}");
        // Upright and symmetric: J2 carries (almost) nothing beyond the offset of the wrist.
        assert!(lean(0.0)[1].abs() < a[1].abs());
    }

    #[test]
    fn line_of_sight_distance() {
        let c = CameraPose { position: Point3::origin(), forward: Vector3::x(), up: Vector3::z() };
        assert!((c.line_of_sight_distance(&Point3::new(100.0, 3.0, 4.0)) - 5.0).abs() < 1e-12);
        assert!((c.line_of_sight_distance(&Point3::new(-3.0, 0.0, 4.0)) - 5.0).abs() < 1e-12);
    }
}
