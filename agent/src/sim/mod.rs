//! The simulated swab cell: a deterministic, seeded physical model of a UR5e-like arm, the deformable swab
//! (elastic handle in series with a wet sponge), the embedded FSR and the 16x16 pad, behind the same
//! [`crate::hal`] traits as the hardware. [`SimCell`] implements `Arm + ForceCell + PressurePad + Clock`;
//! its `Clock::sleep_until(t)` advances the physics to `t`: the world only moves when the loop sleeps.
//!
//! # Layout
//! - [`config`]: every parameter, with units and defaults; [`fault`]: timed fault events.
//! - [`arm`]: TCP servo tracking, latency, protective stop, placeholder joint mapping.
//! - [`tool`]: handle-sponge contact on the nominal geometry of [`crate::hal::tool`], friction and pivot, wetness, distortion.
//! - [`fsr`]: FSR electrical model, sponge transmission, calibration; [`pad`]: the matrix pad and its
//!   commissioning as a force sensor ([`pad::pad_force_calibration`]).
//! - [`characterize`]: the paper's sensor test; [`script`]: a scripted zigzag driver for tests and benches.
//!
//! # Geometry and frames
//! - Base frame: UR convention, z up. The site is the horizontal plane `z = site.surface_z_m` (default
//!   0.05 m); the pad lies on it with cell (0, 0)'s outer corner at `site.pad_origin_m` and extends +x, +y;
//!   `cells[row][col]` has col along base x, row along base y, 6.25 mm pitch.
//! - Tool frame at roll 0 ([`crate::hal::ToolGeometry::nominal_orientation`]): rotation of pi about base x, so tool
//!   z points down (-Z), tool x along +X, tool y along -Y. **The roll axis is tool +y** (the paper's
//!   "end-effector y-axis rolling angle"); a roll increment is applied as q_new = q_current * q_inc about it
//!   ([`crate::hal::Pose::with_roll_increment`] with [`crate::hal::ToolGeometry::roll_axis`]). The paper writes
//!   q_inc with the sine in the x slot; we keep the axis the paper's text names.
//! - The handle leaves the TCP along tool -x, raked `tool.handle_rake_rad` (20 deg) toward tool +z: at roll 0
//!   it points down and toward -X. The sponge's back face is at the handle's end, its working face
//!   `sponge_thickness_m` further along tool +z. A positive roll swings the sponge down (about 0.14 m of
//!   face drop per radian at defaults) and tilts the face.
//! - Contact: the rigid tool's face centre would sit `d` below the surface (the interference). It is taken
//!   up in series by the handle's tip deflection `w` (stiffness 3EI/L^3, damping, tip mass with absorbed
//!   liquid, gravity) and the sponge compression `c = d - w`, with F = k c / (1 - c/c_max)^n hardening toward
//!   full compression (`c_max` = 75% of the thickness). At defaults, 10 N needs ~25 mm of handle bend and
//!   ~5.7 mm of compression: about 0.22 rad of roll from first touch.
//! - Pressure field: separable linear profile over the footprint (lift-off triangle past a/3), its centre
//!   shifted by the face tilt relative to the surface (roll minus the handle's tip slope) and by the pivot:
//!   the face sticks (static friction) until the handle's shear exceeds mu_s N, then slides at mu_k N, and the
//!   pressure centre shifts *against* the stroke (the paper's centroid drift). The footprint is axis-aligned
//!   with the pad (tool yaw is not rasterised).
//! - Wetness (0..1) = absorbed liquid / capacity: grows while in contact at a rate scaled by the site's
//!   wetness and the free capacity; it softens the sponge (to 55% at full), adds its mass at the tip (1 g/ml)
//!   and scales the friction coefficients (x0.75 at full).
//! - Distortion: handle deflection past `distortion_deflection_m` while the pivot ratio (shear over the
//!   static limit) exceeds `distortion_pivot_ratio`, or past `yield_deflection_m`, is one event: counted, and
//!   it leaves a permanent set in the handle.
//!
//! # Measured versus true
//! The traits give what a real cell measures: raw FSR counts, raw pad counts, the arm's reported pose. Ground
//! truth for tests and experiments is separate: [`SimCell::truth`], [`SimCell::true_cell_forces`],
//! [`SimCell::counters`].

pub mod arm;
pub mod characterize;
pub mod config;
pub mod error;
pub mod fault;
pub mod fsr;
pub mod pad;
pub mod rig;
pub mod script;
pub mod tool;

mod cell;

pub use cell::{GroundTruth, SimCell, SimCounters};
pub use config::{ArmConfig, FsrConfig, PadConfig, SimConfig, SiteConfig, ToolConfig};
pub use error::SimError;
pub use fault::{FaultEvent, FaultKind, Sensor};
pub use fsr::FsrElectrical;
pub use rig::{SimCellRig, SimCellRigError};
pub use tool::ToolGeometry;
