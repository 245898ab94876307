//! The swab: the elastic handle in series with the wet sponge, friction and pivot, wetness, distortion, on
//! the tool's nominal geometry ([`crate::hal::tool`], built here from the simulator's configuration). See
//! the parent module's doc for frames and the mapping from TCP pose to contact.

use nalgebra::{Vector2, Vector3};

use super::config::{FsrConfig, SiteConfig, ToolConfig};
use super::fsr;

/// Gravity, m/s^2.
const G: f64 = 9.81;
/// Above this compression ratio the hardening law continues linearly (keeps the force finite).
const RHO_LINEAR: f64 = 0.97;

pub use crate::hal::tool::ToolGeometry;

impl ToolGeometry {
    /// The nominal geometry of the simulated tool over the simulated site.
    pub fn from_config(tool: &ToolConfig, site: &SiteConfig) -> Self {
        Self::new(tool.handle_length_m, tool.handle_rake_rad, tool.sponge_thickness_m, site.surface_z_m)
    }
}

/// Sponge compression law F = k c / (1 - c/c_max)^n, hardening toward full compression; returns (F, dF/dc).
/// Beyond rho = 0.97 it continues with the slope reached there, so force and slope stay finite.
pub fn sponge_force(k: f64, c_max: f64, n: f64, c: f64) -> (f64, f64) {
    if c <= 0.0 {
        return (0.0, 0.0);
    }
    let law = |c: f64| {
        let r = 1.0 - c / c_max;
        // libm's pow returns r exactly for n = 1 (the linear sponge, the default): skip the call there.
        let rn = if n == 1.0 { r } else { r.powf(n) };
        let f = k * c / rn;
        let df = k / rn + k * c * n / (c_max * r.powf(n + 1.0));
        (f, df)
    };
    let c_lin = RHO_LINEAR * c_max;
    if c <= c_lin {
        law(c)
    } else {
        let (f, df) = law(c_lin);
        (f + df * (c - c_lin), df)
    }
}

/// Inverse of [`sponge_force`] (compression at force `f`), by bisection: used off the hot path only.
pub fn sponge_compression(k: f64, c_max: f64, n: f64, f: f64) -> f64 {
    if f <= 0.0 {
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0, c_max);
    while sponge_force(k, c_max, n, hi).0 < f {
        hi *= 2.0;
    }
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if sponge_force(k, c_max, n, mid).0 < f {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The pressure distribution over the footprint, separable in x and y: each axis a normalised linear
/// profile (or, past the lift-off offset a/3, a triangle on a shrinking contact strip) with the requested
/// centroid offset.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Profile1d {
    /// Support [lo, hi] relative to the footprint centre.
    pub lo: f64,
    pub hi: f64,
    /// Density p(x) = a0 + a1 x on the support, integrating to 1.
    pub a0: f64,
    pub a1: f64,
}

impl Profile1d {
    /// Profile over [-half, half] with centroid `e` (clamped to 0.95 half).
    pub fn new(half: f64, e: f64) -> Self {
        let e = e.clamp(-0.95 * half, 0.95 * half);
        if e.abs() <= half / 3.0 {
            // Linear p = (1 + g x) / (2a), centroid g a^2 / 3.
            let g = 3.0 * e / (half * half);
            Self { lo: -half, hi: half, a0: 1.0 / (2.0 * half), a1: g / (2.0 * half) }
        } else {
            // Triangle rising from zero at x0 to the edge; centroid = edge - (edge - x0) / 3.
            let s = e.signum();
            let edge = s * half;
            let x0 = 3.0 * e - 2.0 * edge;
            let len = (edge - x0).abs();
            let slope = s * 2.0 / (len * len);
            let (lo, hi) = if s > 0.0 { (x0, edge) } else { (edge, x0) };
            Self { lo, hi, a0: -slope * x0, a1: slope }
        }
    }

    /// Integral of the density over [x0, x1] (relative coordinates).
    pub fn integral(&self, x0: f64, x1: f64) -> f64 {
        let a = x0.max(self.lo);
        let b = x1.min(self.hi);
        if b <= a {
            0.0
        } else {
            self.a0 * (b - a) + 0.5 * self.a1 * (b * b - a * a)
        }
    }

    /// Density at x relative to the uniform density 1/(2 half).
    pub fn relative_density(&self, x: f64, half: f64) -> f64 {
        if x < self.lo || x > self.hi {
            0.0
        } else {
            (self.a0 + self.a1 * x) * 2.0 * half
        }
    }
}

/// The state of the swab and its contact with the site. All values are ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Swab {
    cfg: ToolConfig,
    fsr_cfg: FsrConfig,
    surface_z: f64,
    site_wetness: f64,
    c_max: f64,
    /// Handle tip deflection away from the surface (+Z), metres, and its rate.
    pub deflection: f64,
    pub deflection_rate: f64,
    /// Sponge compression, metres.
    pub compression: f64,
    /// Normal contact force, newtons.
    pub force: f64,
    /// Where the footprint centre sits on the surface (base x, y), metres.
    pub footprint: Vector2<f64>,
    /// Where the rigid tool would put it.
    pub rigid_footprint: Vector2<f64>,
    /// Tangential force the handle pushes the sponge with (the surface pushes back), newtons.
    pub tangential: Vector2<f64>,
    /// Pressure-centre offset from the footprint centre, metres.
    pub pressure_offset: Vector2<f64>,
    pub profile_x: Profile1d,
    pub profile_y: Profile1d,
    /// Load on the embedded FSR element, newtons.
    /// Pressure at the FSR disc relative to the footprint's mean (the load on the element is computed on
    /// demand by [`Swab::fsr_load`]: the FSR samples at half the physics rate).
    fsr_local: f64,
    pub sticking: bool,
    /// Absorbed liquid, millilitres.
    pub absorbed_ml: f64,
    /// Permanent set of the handle from distortion events, metres.
    pub permanent_set: f64,
    pub distortion_events: u64,
    pub slip_onsets: u64,
    distortion_armed: bool,
    prev_interference: Option<f64>,
}

impl Swab {
    pub fn new(cfg: &ToolConfig, site: &SiteConfig, fsr_cfg: &FsrConfig) -> Self {
        let half_x = 0.5 * cfg.footprint_x_m;
        let half_y = 0.5 * cfg.footprint_y_m;
        Self {
            c_max: cfg.sponge_max_compression_ratio * cfg.sponge_thickness_m,
            deflection: -cfg.tip_mass_dry_kg * G / cfg.handle_bending_stiffness_n_per_m,
            deflection_rate: 0.0,
            compression: 0.0,
            force: 0.0,
            footprint: Vector2::zeros(),
            rigid_footprint: Vector2::zeros(),
            tangential: Vector2::zeros(),
            pressure_offset: Vector2::zeros(),
            profile_x: Profile1d::new(half_x, 0.0),
            profile_y: Profile1d::new(half_y, 0.0),
            fsr_local: 0.0,
            sticking: true,
            absorbed_ml: cfg.initial_wetness * cfg.absorb_capacity_ml,
            permanent_set: 0.0,
            distortion_events: 0,
            slip_onsets: 0,
            distortion_armed: true,
            prev_interference: None,
            cfg: cfg.clone(),
            fsr_cfg: fsr_cfg.clone(),
            surface_z: site.surface_z_m,
            site_wetness: site.site_wetness,
        }
    }

    /// Wetness 0..1: absorbed liquid over capacity.
    pub fn wetness(&self) -> f64 {
        (self.absorbed_ml / self.cfg.absorb_capacity_ml).clamp(0.0, 1.0)
    }

    /// Sponge stiffness at the current wetness (wet foam is softer), N/m.
    pub fn sponge_stiffness(&self) -> f64 {
        self.cfg.sponge_stiffness_dry_n_per_m * (1.0 - self.cfg.wet_softening * self.wetness())
    }

    /// Mass at the handle tip, sponge plus absorbed liquid (1 g/ml), kg.
    pub fn tip_mass(&self) -> f64 {
        self.cfg.tip_mass_dry_kg + 1e-3 * self.absorbed_ml
    }

    /// (static, kinetic) friction coefficients at the current wetness.
    pub fn friction(&self) -> (f64, f64) {
        let scale = 1.0 + (self.cfg.friction_wet_factor - 1.0) * self.wetness();
        (self.cfg.friction_static_dry * scale, self.cfg.friction_kinetic_dry * scale)
    }

    /// Compression ratio c / c_max.
    pub fn compression_ratio(&self) -> f64 {
        self.compression / self.c_max
    }

    /// Full compression, metres.
    pub fn max_compression(&self) -> f64 {
        self.c_max
    }

    /// Adds absorbed liquid (wetness jump fault), as a fraction of capacity.
    pub fn add_wetness(&mut self, delta: f64) {
        self.absorbed_ml =
            (self.absorbed_ml + delta * self.cfg.absorb_capacity_ml).min(self.cfg.absorb_capacity_ml);
    }

    /// Advances the swab by `h` seconds with the rigid face at `face` (base frame), face normal `normal`,
    /// handle direction `handle_dir` (horizontal unit).
    pub fn step(&mut self, face: &Vector3<f64>, normal: &Vector3<f64>, handle_dir: &Vector2<f64>, h: f64) {
        let (surface_z, site_wetness) = (self.surface_z, self.site_wetness);
        let cfg = &self.cfg;
        let k_h = cfg.handle_bending_stiffness_n_per_m;
        let b_h = cfg.handle_damping_n_s_per_m;
        let b_s = cfg.sponge_damping_n_s_per_m;
        let k_s = self.sponge_stiffness();
        let n = cfg.sponge_hardening_exponent;
        let m = self.tip_mass();

        // Interference of the rigid tool with the surface; the permanent set lifts the tip.
        let d = surface_z - face.z - self.permanent_set;
        let d_rate = self.prev_interference.map_or(0.0, |p| (d - p) / h);
        self.prev_interference = Some(d);

        // Series handle-sponge: m w'' = F_contact(d - w, d' - w') - k_h w - b_h w' - m g, integrated by
        // linearised backward Euler (stable for the stiff hardening near full compression).
        let (w, v) = (self.deflection, self.deflection_rate);
        let c = d - w;
        let (fs, dfs) = sponge_force(k_s, self.c_max, n, c);
        let (f_contact, kw, kv) = if c > 0.0 {
            let f = fs + b_s * (d_rate - v);
            if f > 0.0 {
                (f, -(dfs + k_h), -(b_s + b_h))
            } else {
                (0.0, -k_h, -b_h)
            }
        } else {
            (0.0, -k_h, -b_h)
        };
        let f_net = f_contact - k_h * w - b_h * v - m * G;
        let v_new = (v + h / m * (f_net - kv * v)) / (1.0 - h * h * kw / m - h * kv / m);
        self.deflection = w + h * v_new;
        self.deflection_rate = v_new;

        let c = d - self.deflection;
        self.compression = c.max(0.0);
        self.force = if c > 0.0 {
            (sponge_force(k_s, self.c_max, n, c).0 + b_s * (d_rate - v_new)).max(0.0)
        } else {
            0.0
        };

        // Lateral: elasto-plastic friction. The face sticks until the handle's shear force exceeds mu_s N,
        // then slides at mu_k N; off contact it follows the rigid tool.
        self.rigid_footprint = Vector2::new(face.x, face.y);
        let (mu_s, mu_k) = self.friction();
        let k_l = cfg.lateral_stiffness_n_per_m;
        if self.force > 0.0 {
            let s = self.rigid_footprint - self.footprint;
            let ft = k_l * s.norm();
            let limit = if self.sticking { mu_s } else { mu_k } * self.force;
            if ft > limit {
                let s_max = mu_k * self.force / k_l;
                self.footprint = self.rigid_footprint - s * (s_max / s.norm());
                if self.sticking {
                    self.slip_onsets += 1;
                }
                self.sticking = false;
            } else if ft < 0.95 * mu_k * self.force {
                self.sticking = true;
            }
            self.tangential = k_l * (self.rigid_footprint - self.footprint);
            // Wetness: the sponge absorbs site liquid while in contact, slowing as it saturates.
            let free = 1.0 - self.absorbed_ml / cfg.absorb_capacity_ml;
            self.absorbed_ml += cfg.absorb_rate_ml_per_s * site_wetness * free.max(0.0) * h;
        } else {
            self.footprint = self.rigid_footprint;
            self.tangential = Vector2::zeros();
            self.sticking = true;
        }

        // Pressure centre. Face tilt: the face plane through its centre with normal n (pointing into the
        // surface, n_z < 0) satisfies n_xy . dp + n_z dz = 0, so it rises (dz > 0, less compression) where
        // n_xy points: the compression slope is g = -n_xy / -n_z. (This was once written +n_xy / -n_z, which
        // put the rolled face's low edge on the wrong side: rolling the sponge down lowers its *far* edge,
        // the one away from the gripper, as the roll's rotation about the TCP moves far points most.) The
        // handle's bending rotates the face back toward its root by the cantilever tip slope 1.5 w / L, the
        // opposite way: contact angle alignment (phase 1) is the roll at which the two cancel. On an elastic
        // foundation a slope g shifts the centre by a^2 g / (3 c) per axis (a = half footprint).
        let half_x = 0.5 * cfg.footprint_x_m;
        let half_y = 0.5 * cfg.footprint_y_m;
        if self.force > 0.0 {
            let nz = (-normal.z).max(1e-3);
            let psi = 1.5 * self.deflection.max(0.0) / cfg.handle_length_m;
            let g = -Vector2::new(normal.x, normal.y) / nz - handle_dir * psi;
            let c_eff = self.compression.max(1e-4);
            let e_tilt = Vector2::new(half_x * half_x * g.x, half_y * half_y * g.y) / (3.0 * c_eff);
            // Pivot: the paper observes the centroid trailing a lateral stroke (the sponge sticks and the
            // elastic handle leans, loading the trailing edge). We model the net effect as a shift against
            // the shear, e = -gain h_free F_t / N; the rigid-block moment balance alone would shift it forward,
            // which contradicts the paper's observation, hence the phenomenological form.
            let h_free = cfg.sponge_thickness_m - self.compression;
            let e_pivot = -cfg.pivot_gain * h_free * self.tangential / self.force;
            self.pressure_offset = e_tilt + e_pivot;
        } else {
            self.pressure_offset = Vector2::zeros();
        }
        self.profile_x = Profile1d::new(half_x, self.pressure_offset.x);
        self.profile_y = Profile1d::new(half_y, self.pressure_offset.y);
        // The FSR disc sits at the footprint centre: it sees the local pressure times the transmission.
        self.fsr_local =
            self.profile_x.relative_density(0.0, half_x) * self.profile_y.relative_density(0.0, half_y);

        // Distortion: driving the handle far (by roll or depth) while the sponge pivots near its friction limit,
        // or past yield, bends the handle for good. Counted on the rising edge; re-armed once it unloads.
        let pivot_ratio = if self.force > 0.0 { self.tangential.norm() / (mu_s * self.force) } else { 0.0 };
        let pivoting = pivot_ratio >= cfg.distortion_pivot_ratio;
        if self.distortion_armed
            && ((self.deflection > cfg.distortion_deflection_m && pivoting)
                || self.deflection > cfg.yield_deflection_m)
        {
            self.distortion_events += 1;
            self.permanent_set += cfg.distortion_set_m;
            self.distortion_armed = false;
        } else if !self.distortion_armed && self.deflection < 0.7 * cfg.distortion_deflection_m {
            self.distortion_armed = true;
        }
    }

    /// Load on the embedded FSR element, newtons: the local pressure times the transmission.
    pub fn fsr_load(&self) -> f64 {
        self.force * self.fsr_local * fsr::transmission(&self.fsr_cfg, self.compression_ratio())
    }

    /// Pivot ratio: tangential force over the static friction limit (1 = about to slip).
    pub fn pivot_ratio(&self) -> f64 {
        if self.force > 0.0 {
            self.tangential.norm() / (self.friction().0 * self.force)
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profiles_integrate_to_one_with_the_requested_centroid() {
        for e in [-0.018, -0.01, -0.002, 0.0, 0.004, 0.012, 0.019] {
            let p = Profile1d::new(0.02, e);
            let total = p.integral(-1.0, 1.0);
            // Centroid by fine quadrature of the density.
            let n = 20_000;
            let mut m = 0.0;
            for i in 0..n {
                let x0 = -0.02 + 0.04 * i as f64 / n as f64;
                let x1 = x0 + 0.04 / n as f64;
                m += p.integral(x0, x1) * 0.5 * (x0 + x1);
            }
            assert!((total - 1.0).abs() < 1e-12, "e {e} total {total}");
            // Midpoint quadrature error on 2 um bins is ~1e-9 m.
            assert!((m - e).abs() < 1e-7, "e {e} centroid {m}");
        }
    }

    #[test]
    fn sponge_law_hardens_and_inverts() {
        let (k, cm, n) = (500.0, 0.015, 1.0);
        let (f1, s1) = sponge_force(k, cm, n, 0.003);
        let (f2, s2) = sponge_force(k, cm, n, 0.012);
        assert!(f2 > f1 && s2 > 4.0 * s1, "slope must harden: {s1} {s2}");
        let c = sponge_compression(k, cm, n, 10.0);
        assert!((sponge_force(k, cm, n, c).0 - 10.0).abs() < 1e-9);
    }

    #[test]
    fn geometry_places_the_face_where_asked() {
        let g = ToolGeometry::from_config(&ToolConfig::default(), &SiteConfig::default());
        let pose = g.tcp_pose_for_sponge([0.4, 0.01], 0.005, 0.1);
        let face = g.face_centre(&pose);
        assert!((face - Vector3::new(0.4, 0.01, 0.045)).norm() < 1e-12);
        assert!((ToolGeometry::roll_of(&pose.orientation) - 0.1).abs() < 1e-12);
        // Positive roll presses: at the same TCP, more roll lowers the face.
        let rolled = pose.with_roll_increment(&ToolGeometry::roll_axis(), 0.05);
        assert!(g.face_centre(&rolled).z < face.z - 0.005);
    }
}
