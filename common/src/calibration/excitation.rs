//! The calibration plans' excitation: the maximal-length PRBS of the small-signal and master
//! bursts, and the slew-limited ramp a command moves along (to the start, and down on an abort).

/// A maximal-length 15-bit PRBS (x¹⁵ + x¹⁴ + 1), one period.
pub fn prbs15() -> Vec<bool> {
    let mut s: u16 = 1;
    (0..32767)
        .map(|_| {
            let bit = ((s >> 14) ^ (s >> 13)) & 1;
            s = ((s << 1) | bit) & 0x7fff;
            bit == 1
        })
        .collect()
}

/// The next command of a ramp from `v` toward `target` at `slew` (V/s) over `dt` (s).
pub fn ramp_toward(v: f64, target: f64, slew_v_per_s: f64, dt_s: f64) -> f64 {
    let step = slew_v_per_s * dt_s;
    v + (target - v).clamp(-step, step)
}
