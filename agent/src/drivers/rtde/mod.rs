//! The UR e-Series over RTDE (protocol version 2, TCP port 30004).
//!
//! - [`proto`]: the wire format (package types, big-endian fields, recipes).
//! - [`client`]: [`RtdeArm`], the [`Arm`](crate::hal::Arm) driver: handshake, a reader thread keeping the
//!   latest state, servo targets through input registers, reconnection with back-off.
//! - [`server`]: [`RtdeSimServer`], a loopback controller simulator generic over any `hal::Arm` physics,
//!   which runs the semantics of `agent/urscript/swab_servo.script` and its watchdog.
//!
//! Register contract with `swab_servo.script` (registers 24..47 are reserved for RTDE clients; 0..23
//! are shared with the fieldbus adapters, so we stay clear of them):

pub mod client;
pub mod proto;
pub mod server;

pub use client::{ControllerVersion, RtdeArm, RtdeConfig, RtdeSnapshot, RtdeStats};
pub use server::{RtdeSimConfig, RtdeSimProbe, RtdeSimServer, RtdeSimStats};

/// `input_int_register_24`: what the script should do ([`MODE_IDLE`], [`MODE_SERVO`], [`MODE_STOP`]).
pub const REG_MODE: usize = 24;
/// `input_int_register_25`: watchdog counter, changed by every agent update (never 0 once running).
pub const REG_COUNTER: usize = 25;
/// `input_double_register_24..=29`: servo target pose `[x, y, z, rx, ry, rz]` (UR rotation vector).
pub const REG_TARGET: usize = 24;
/// Mode: hold position, do not servo.
pub const MODE_IDLE: i32 = 0;
/// Mode: servoL to the target registers.
pub const MODE_SERVO: i32 = 1;
/// Mode: trigger a protective stop.
pub const MODE_STOP: i32 = 2;

/// `output_int_register_24`: the last counter value the script applied (its heartbeat).
pub const OUT_REG_APPLIED: usize = 24;
/// `output_int_register_25`: the script's state ([`SCRIPT_WAITING`] ...).
pub const OUT_REG_STATE: usize = 25;
/// Script state: waiting for the first agent update (watchdog not armed yet).
pub const SCRIPT_WAITING: i32 = 0;
/// Script state: running, watchdog armed.
pub const SCRIPT_RUNNING: i32 = 1;
/// Script state: a stop was requested by the agent.
pub const SCRIPT_STOP_REQUESTED: i32 = 2;

/// The output recipe the client asks for, in order.
pub const OUTPUT_RECIPE: [&str; 8] = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "robot_mode",
    "safety_status",
    "runtime_state",
    "output_int_register_24",
    "output_int_register_25",
];

/// The input recipe the client registers, in order: mode, counter, target pose.
pub const INPUT_RECIPE: [&str; 8] = [
    "input_int_register_24",
    "input_int_register_25",
    "input_double_register_24",
    "input_double_register_25",
    "input_double_register_26",
    "input_double_register_27",
    "input_double_register_28",
    "input_double_register_29",
];
