//! The RTDE wire format (protocol version 2), shared by the client and the loopback simulator.
//!
//! Every package is `u16 size | u8 type | payload`, big-endian, `size` counting the 3-byte header.
//! Reference: Universal Robots, "Real-Time Data Exchange (RTDE) Guide" (e-Series, protocol v2).

use crate::drivers::DriverError;

/// `V`: request protocol version (`u16`); reply `u8` accepted.
pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
/// `v`: get controller version; reply `u32` major, minor, bugfix, build.
pub const GET_URCONTROL_VERSION: u8 = b'v';
/// `M`: text message (v2: `u8` len, message, `u8` len, source, `u8` warning level).
pub const TEXT_MESSAGE: u8 = b'M';
/// `U`: data package (`u8` recipe id, then the recipe's fields).
pub const DATA_PACKAGE: u8 = b'U';
/// `O`: setup outputs (v2: `f64` frequency, comma-separated names); reply `u8` recipe id, types.
pub const SETUP_OUTPUTS: u8 = b'O';
/// `I`: setup inputs (comma-separated names); reply `u8` recipe id, types.
pub const SETUP_INPUTS: u8 = b'I';
/// `S`: start streaming; reply `u8` accepted.
pub const START: u8 = b'S';
/// `P`: pause streaming; reply `u8` accepted.
pub const PAUSE: u8 = b'P';

/// The protocol version this crate speaks.
pub const PROTOCOL_VERSION: u16 = 2;
/// The header length: `u16` size and `u8` type.
pub const HEADER_LEN: usize = 3;
/// Largest package the protocol can express.
pub const MAX_PACKAGE: usize = u16::MAX as usize;

/// RTDE field types (the names the controller uses in recipe replies).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldType {
    Bool,
    Uint8,
    Uint32,
    Uint64,
    Int32,
    Double,
    Vector3d,
    Vector6d,
    Vector6Int32,
    Vector6Uint32,
}

impl FieldType {
    /// The controller's name for the type.
    pub fn name(self) -> &'static str {
        match self {
            FieldType::Bool => "BOOL",
            FieldType::Uint8 => "UINT8",
            FieldType::Uint32 => "UINT32",
            FieldType::Uint64 => "UINT64",
            FieldType::Int32 => "INT32",
            FieldType::Double => "DOUBLE",
            FieldType::Vector3d => "VECTOR3D",
            FieldType::Vector6d => "VECTOR6D",
            FieldType::Vector6Int32 => "VECTOR6INT32",
            FieldType::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    /// Parses a type name from a recipe reply.
    pub fn from_name(s: &str) -> Option<Self> {
        Some(match s {
            "BOOL" => FieldType::Bool,
            "UINT8" => FieldType::Uint8,
            "UINT32" => FieldType::Uint32,
            "UINT64" => FieldType::Uint64,
            "INT32" => FieldType::Int32,
            "DOUBLE" => FieldType::Double,
            "VECTOR3D" => FieldType::Vector3d,
            "VECTOR6D" => FieldType::Vector6d,
            "VECTOR6INT32" => FieldType::Vector6Int32,
            "VECTOR6UINT32" => FieldType::Vector6Uint32,
            _ => return None,
        })
    }

    /// Encoded size in bytes.
    pub fn size(self) -> usize {
        match self {
            FieldType::Bool | FieldType::Uint8 => 1,
            FieldType::Uint32 | FieldType::Int32 => 4,
            FieldType::Uint64 | FieldType::Double => 8,
            FieldType::Vector3d => 24,
            FieldType::Vector6d => 48,
            FieldType::Vector6Int32 | FieldType::Vector6Uint32 => 24,
        }
    }
}

/// Appends a package with the given type and payload written by `fill` into `out` (cleared first).
/// `out` keeps its capacity, so a reused buffer does not allocate.
pub fn encode_package(out: &mut Vec<u8>, kind: u8, fill: impl FnOnce(&mut Vec<u8>)) {
    out.clear();
    out.extend_from_slice(&[0, 0, kind]);
    fill(out);
    let size = out.len().min(MAX_PACKAGE) as u16;
    out[0..2].copy_from_slice(&size.to_be_bytes());
}

/// Splits one complete package off the front of `buf`: returns `(type, payload range, total length)`,
/// `Ok(None)` when more bytes are needed.
pub fn split_package(buf: &[u8]) -> Result<Option<(u8, std::ops::Range<usize>, usize)>, DriverError> {
    if buf.len() < HEADER_LEN {
        return Ok(None);
    }
    let size = u16::from_be_bytes([buf[0], buf[1]]) as usize;
    if size < HEADER_LEN {
        return Err(DriverError::BadPackageSize { size });
    }
    if buf.len() < size {
        return Ok(None);
    }
    Ok(Some((buf[2], HEADER_LEN..size, size)))
}

/// A cursor reading big-endian fields from a payload, failing with the package and the needed length.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    package: char,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8], package: u8) -> Self {
        Self { buf, pos: 0, package: package as char }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], DriverError> {
        if self.pos + n > self.buf.len() {
            return Err(DriverError::ShortPayload {
                package: self.package,
                len: self.buf.len(),
                need: self.pos + n,
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub fn u8(&mut self) -> Result<u8, DriverError> {
        Ok(self.take(1)?[0])
    }
    pub fn u16(&mut self) -> Result<u16, DriverError> {
        let b = self.take(2)?;
        Ok(u16::from_be_bytes([b[0], b[1]]))
    }
    pub fn u32(&mut self) -> Result<u32, DriverError> {
        let b = self.take(4)?;
        Ok(u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }
    pub fn i32(&mut self) -> Result<i32, DriverError> {
        Ok(self.u32()? as i32)
    }
    pub fn u64(&mut self) -> Result<u64, DriverError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_be_bytes(a))
    }
    pub fn f64(&mut self) -> Result<f64, DriverError> {
        Ok(f64::from_bits(self.u64()?))
    }
    pub fn vec6(&mut self) -> Result<[f64; 6], DriverError> {
        let mut v = [0.0; 6];
        for x in &mut v {
            *x = self.f64()?;
        }
        Ok(v)
    }
    /// A `u8`-length-prefixed string (text messages).
    pub fn short_str(&mut self) -> Result<&'a [u8], DriverError> {
        let n = self.u8()? as usize;
        self.take(n)
    }
    /// The rest of the payload.
    pub fn rest(&mut self) -> &'a [u8] {
        let s = &self.buf[self.pos..];
        self.pos = self.buf.len();
        s
    }
    /// Skips one field of type `t`.
    pub fn skip(&mut self, t: FieldType) -> Result<(), DriverError> {
        self.take(t.size()).map(|_| ())
    }
}

/// Parses a recipe reply's comma-separated type list against the requested names.
/// `NOT_FOUND` and `IN_USE` are reported with the offending variable.
pub fn parse_recipe_types(names: &[&str], types: &[u8]) -> Result<Vec<FieldType>, DriverError> {
    let text = String::from_utf8_lossy(types);
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != names.len() {
        return Err(DriverError::RecipeLength { expected: names.len(), got: parts.len() });
    }
    parts
        .iter()
        .zip(names)
        .enumerate()
        .map(|(index, (t, name))| match *t {
            "NOT_FOUND" => Err(DriverError::VariableNotFound { index, name: name.to_string() }),
            "IN_USE" => Err(DriverError::InputInUse { index, name: name.to_string() }),
            other => FieldType::from_name(other).ok_or_else(|| DriverError::TypeMismatch {
                index,
                name: name.to_string(),
                expected: "a known RTDE type",
                got: other.to_string(),
            }),
        })
        .collect()
}

/// UR `robot_mode` codes (RTDE guide): -1 no controller, 0 disconnected ... 8 updating firmware.
pub fn robot_mode_from_code(code: i32) -> crate::hal::RobotMode {
    use crate::hal::RobotMode::*;
    match code {
        1 => ConfirmSafety,
        2 => Booting,
        3 => PowerOff,
        4 => PowerOn,
        5 => Idle,
        6 => Backdrive,
        7 => Running,
        8 => UpdatingFirmware,
        // -1 (no controller), 0 and unknown codes: the arm cannot be commanded.
        _ => Disconnected,
    }
}

/// The code the controller sends for a robot mode.
pub fn robot_mode_code(m: crate::hal::RobotMode) -> i32 {
    use crate::hal::RobotMode::*;
    match m {
        Disconnected => 0,
        ConfirmSafety => 1,
        Booting => 2,
        PowerOff => 3,
        PowerOn => 4,
        Idle => 5,
        Backdrive => 6,
        Running => 7,
        UpdatingFirmware => 8,
    }
}

/// UR `safety_status` codes (RTDE guide): 1 normal, 2 reduced, 3 protective stop, 4 recovery,
/// 5 safeguard stop, 6 system e-stop, 7 robot e-stop, 8 violation, 9 fault, 10.. other stops.
pub fn safety_mode_from_code(code: i32) -> crate::hal::SafetyMode {
    use crate::hal::SafetyMode::*;
    match code {
        1 => Normal,
        2 => Reduced,
        3 => ProtectiveStop,
        4 => Recovery,
        // 12 automatic-mode safeguard stop, 13 three-position enabling stop: both safeguard stops.
        5 | 12 | 13 => SafeguardStop,
        6 => SystemEmergencyStop,
        7 => RobotEmergencyStop,
        8 => Violation,
        // 9 fault, 10 validate joint id, 11 undefined and unknown codes: treat as a fault (no motion).
        _ => Fault,
    }
}

/// The code the controller sends for a safety mode.
pub fn safety_mode_code(m: crate::hal::SafetyMode) -> i32 {
    use crate::hal::SafetyMode::*;
    match m {
        Normal => 1,
        Reduced => 2,
        ProtectiveStop => 3,
        Recovery => 4,
        SafeguardStop => 5,
        SystemEmergencyStop => 6,
        RobotEmergencyStop => 7,
        Violation => 8,
        Fault => 9,
    }
}

/// UR `runtime_state` codes: 0 stopping, 1 stopped, 2 playing, 3 pausing, 4 paused, 5 resuming.
pub const RUNTIME_PLAYING: u32 = 2;
/// `runtime_state`: program stopped.
pub const RUNTIME_STOPPED: u32 = 1;

/// A UR pose vector `[x, y, z, rx, ry, rz]` (rotation vector, radians) to a [`crate::hal::Pose`].
pub fn pose_from_ur(v: &[f64; 6]) -> crate::hal::Pose {
    use nalgebra::{UnitQuaternion, Vector3};
    crate::hal::Pose::new(
        Vector3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(v[3], v[4], v[5])),
    )
}

/// A [`crate::hal::Pose`] to a UR pose vector (rotation vector of angle in [0, pi]).
pub fn pose_to_ur(p: &crate::hal::Pose) -> [f64; 6] {
    let r = p.orientation.scaled_axis();
    [p.position.x, p.position.y, p.position.z, r.x, r.y, r.z]
}

/// Incremental package reader over a byte stream: buffers partial reads, yields whole packages.
/// The buffer is allocated once; payload ranges index into [`PackageStream::bytes`] and stay valid until
/// the next [`PackageStream::fill`].
pub struct PackageStream {
    buf: Vec<u8>,
    start: usize,
    end: usize,
}

impl Default for PackageStream {
    fn default() -> Self {
        Self { buf: vec![0; 2 * MAX_PACKAGE], start: 0, end: 0 }
    }
}

impl PackageStream {
    /// Drops buffered bytes (after a reconnection).
    pub fn reset(&mut self) {
        self.start = 0;
        self.end = 0;
    }

    /// One read from `src` into the buffer. `Ok(0)` means end of stream.
    pub fn fill(&mut self, src: &mut impl std::io::Read) -> std::io::Result<usize> {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        let n = src.read(&mut self.buf[self.end..])?;
        self.end += n;
        Ok(n)
    }

    /// The next complete package: `(type, payload range)`, consumed from the buffer.
    pub fn next_package(&mut self) -> Result<Option<(u8, std::ops::Range<usize>)>, DriverError> {
        match split_package(&self.buf[self.start..self.end])? {
            None => Ok(None),
            Some((kind, payload, total)) => {
                let r = self.start + payload.start..self.start + payload.end;
                self.start += total;
                Ok(Some((kind, r)))
            }
        }
    }

    /// The buffer that payload ranges index.
    pub fn bytes(&self) -> &[u8] {
        &self.buf
    }

    /// Waits (polling `src`, whose read timeout must be short) for a package of type `kind`, skipping text
    /// messages; any other package type is a protocol error.
    pub fn expect(
        &mut self,
        src: &mut impl std::io::Read,
        kind: u8,
        timeout: std::time::Duration,
        context: &'static str,
    ) -> Result<std::ops::Range<usize>, DriverError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            while let Some((k, r)) = self.next_package()? {
                if k == kind {
                    return Ok(r);
                }
                if k != TEXT_MESSAGE {
                    return Err(DriverError::UnexpectedPackage { expected: kind as char, got: k });
                }
            }
            if std::time::Instant::now() >= deadline {
                return Err(DriverError::Timeout { context, millis: timeout.as_millis() as u64 });
            }
            match self.fill(src) {
                Ok(0) => {
                    return Err(DriverError::Io {
                        context,
                        kind: std::io::ErrorKind::UnexpectedEof,
                        message: "connection closed by peer".into(),
                    })
                }
                Ok(_) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock
                            | std::io::ErrorKind::TimedOut
                            | std::io::ErrorKind::Interrupted
                    ) => {}
                Err(e) => return Err(DriverError::io(context, &e)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn package_header_is_big_endian_and_counts_itself() {
        let mut buf = Vec::new();
        encode_package(&mut buf, REQUEST_PROTOCOL_VERSION, |b| b.extend_from_slice(&2u16.to_be_bytes()));
        assert_eq!(buf, vec![0x00, 0x05, b'V', 0x00, 0x02]);
        let (kind, payload, total) = split_package(&buf).unwrap().unwrap();
        assert_eq!((kind, payload, total), (b'V', 3..5, 5));
        assert_eq!(split_package(&buf[..4]).unwrap(), None);
        assert_eq!(split_package(&[0, 2, b'V']), Err(DriverError::BadPackageSize { size: 2 }));
    }

    #[test]
    fn recipe_reply_errors_name_the_variable() {
        let names = ["timestamp", "actual_q", "bogus"];
        let err = parse_recipe_types(&names, b"DOUBLE,VECTOR6D,NOT_FOUND").unwrap_err();
        assert_eq!(err, DriverError::VariableNotFound { index: 2, name: "bogus".into() });
        let err = parse_recipe_types(&names[..1], b"DOUBLE,INT32").unwrap_err();
        assert_eq!(err, DriverError::RecipeLength { expected: 1, got: 2 });
        let ok = parse_recipe_types(&names[..2], b"DOUBLE,VECTOR6D").unwrap();
        assert_eq!(ok, vec![FieldType::Double, FieldType::Vector6d]);
    }

    #[test]
    fn short_payload_names_package_and_length() {
        let mut r = Reader::new(&[1, 2, 3], b'v');
        assert_eq!(r.u32(), Err(DriverError::ShortPayload { package: 'v', len: 3, need: 4 }));
    }

    #[test]
    fn pose_round_trips_through_rotation_vector() {
        let v = [0.4, -0.1, 0.3, 0.2, -2.9, 0.4];
        let back = pose_to_ur(&pose_from_ur(&v));
        // Rotation vector of angle < pi is unique, so the round trip is exact to rounding (1e-12).
        for (a, b) in v.iter().zip(back.iter()) {
            assert!((a - b).abs() < 1e-12, "{v:?} vs {back:?}");
        }
    }

    #[test]
    fn mode_codes_round_trip() {
        use crate::hal::{RobotMode, SafetyMode};
        for m in [RobotMode::Running, RobotMode::Idle, RobotMode::PowerOff, RobotMode::Booting] {
            assert_eq!(robot_mode_from_code(robot_mode_code(m)), m);
        }
        for s in [SafetyMode::Normal, SafetyMode::ProtectiveStop, SafetyMode::RobotEmergencyStop] {
            assert_eq!(safety_mode_from_code(safety_mode_code(s)), s);
        }
        assert_eq!(robot_mode_from_code(-1), RobotMode::Disconnected);
        assert_eq!(safety_mode_from_code(11), SafetyMode::Fault);
    }
}
