//! Hardware drivers: UR e-Series over RTDE, the embedded FSR and the pad over serial. (Being written: issue 8.)
