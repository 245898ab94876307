//! The swab tool's nominal (rigid, undeformed) geometry: where the sponge's working face is for a TCP pose,
//! and the TCP pose that puts it somewhere. The real tool has it as the simulated one does, so it belongs to
//! the hardware description, not to the simulator.
//!
//! Frames: at roll 0 ([`ToolGeometry::nominal_orientation`]) the tool frame is a rotation of pi about base
//! x (tool z down, tool x along +X, tool y along -Y). The roll axis is tool +y (the paper's "end-effector
//! y-axis rolling angle"). The handle leaves the TCP along tool -x, raked toward tool +z; the sponge's back
//! face is at its end and the working face one sponge thickness further along tool +z.

use nalgebra::{UnitQuaternion, Vector2, Vector3};

use super::Pose;

/// Where the sponge is for a given TCP pose (rigid, undeformed tool).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolGeometry {
    /// TCP -> sponge back face, in the tool frame.
    handle_tool: Vector3<f64>,
    /// Sponge back face -> working face, in the tool frame (tool +z).
    sponge_tool: Vector3<f64>,
    surface_z: f64,
}

impl ToolGeometry {
    /// A handle `handle_length_m` long raked `handle_rake_rad` toward tool +z, a sponge
    /// `sponge_thickness_m` thick, over a horizontal site at height `surface_z_m` (base frame).
    pub fn new(
        handle_length_m: f64,
        handle_rake_rad: f64,
        sponge_thickness_m: f64,
        surface_z_m: f64,
    ) -> Self {
        let (s, c) = handle_rake_rad.sin_cos();
        Self {
            handle_tool: handle_length_m * Vector3::new(-c, 0.0, s),
            sponge_tool: Vector3::new(0.0, 0.0, sponge_thickness_m),
            surface_z: surface_z_m,
        }
    }

    /// Nominal tool orientation (roll 0): tool z points down (-Z base), tool x along +X base.
    pub fn nominal_orientation() -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    }

    /// The roll axis in the tool frame: tool +y (the paper's "end-effector y-axis rolling angle").
    pub fn roll_axis() -> nalgebra::Unit<Vector3<f64>> {
        Vector3::y_axis()
    }

    /// Orientation at roll `theta` from nominal: q = q_nominal * q_increment(theta) (paper eq. (q)).
    pub fn orientation(theta: f64) -> UnitQuaternion<f64> {
        Self::nominal_orientation() * UnitQuaternion::from_axis_angle(&Self::roll_axis(), theta)
    }

    /// Roll of an orientation about the tool y axis relative to nominal (the y part of the rotation vector).
    pub fn roll_of(orientation: &UnitQuaternion<f64>) -> f64 {
        (Self::nominal_orientation().inverse() * orientation).scaled_axis().y
    }

    /// Centre of the sponge's working face for the rigid tool at `pose`, base frame.
    pub fn face_centre(&self, pose: &Pose) -> Vector3<f64> {
        pose.position + pose.orientation * (self.handle_tool + self.sponge_tool)
    }

    /// Outward normal of the working face (pointing into the surface at nominal), base frame.
    pub fn face_normal(&self, pose: &Pose) -> Vector3<f64> {
        pose.orientation * Vector3::z()
    }

    /// Horizontal unit direction from the TCP to the sponge (the handle's projection), base frame.
    pub fn handle_direction(&self, pose: &Pose) -> Vector2<f64> {
        let d = pose.orientation * self.handle_tool;
        let xy = Vector2::new(d.x, d.y);
        let n = xy.norm();
        if n > 1e-9 {
            xy / n
        } else {
            Vector2::new(-1.0, 0.0)
        }
    }

    /// The TCP pose that puts the rigid tool's face centre at (x, y) with `interference` metres below the
    /// surface (negative: clearance above it), at roll `theta`.
    pub fn tcp_pose_for_sponge(&self, centre_xy: [f64; 2], interference: f64, theta: f64) -> Pose {
        let q = Self::orientation(theta);
        let face = Vector3::new(centre_xy[0], centre_xy[1], self.surface_z - interference);
        Pose::new(face - q * (self.handle_tool + self.sponge_tool), q)
    }

    /// Height of the surface, base frame.
    pub fn surface_z(&self) -> f64 {
        self.surface_z
    }
}
