//! The simulation's error type: invalid configuration, bad calibration input, characterization output.

/// Everything the simulated cell can refuse or fail at. Configuration errors name the field (dotted path)
/// and the offending value, so a bad scenario file can be fixed without reading the code.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("sim config `{field}` is not finite ({value}); give a finite number")]
    NonFinite { field: &'static str, value: f64 },
    #[error("sim config `{field}` must be > 0, got {value}")]
    NonPositive { field: &'static str, value: f64 },
    #[error("sim config `{field}` = {value} is outside [{min}, {max}]")]
    OutOfRange { field: &'static str, value: f64, min: f64, max: f64 },
    #[error("sim config `{field}` = {value} is outside [{min}, {max}]")]
    CountOutOfRange { field: &'static str, value: u64, min: u64, max: u64 },
    #[error("sim config `pad.dead_cells[{index}]` = ({row}, {col}) is off the 16x16 pad")]
    DeadCellOffPad { index: usize, row: usize, col: usize },
    #[error("sim config `faults[{index}]`: {reason}")]
    BadFault { index: usize, reason: &'static str },
    #[error("ADC value {adc} is above the 12-bit range 0..=4095")]
    AdcOutOfRange { adc: u16 },
    #[error("ADC value {adc} is at or above the divider's saturation: the force cannot be recovered")]
    AdcSaturated { adc: u16 },
    #[error("characterization option `{field}` = {value} is invalid: {reason}")]
    BadCharacterization { field: &'static str, value: f64, reason: &'static str },
    #[error("writing characterization output {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("writing characterization CSV {path}: {source}")]
    Csv { path: String, source: csv::Error },
    #[error("drawing characterization plot {path}: {message}")]
    Plot { path: String, message: String },
    #[error("pad commissioning: {reason}")]
    PadCommissioning { reason: String },
    #[error("sim config file {path}: {reason}")]
    File { path: String, reason: String },
}
