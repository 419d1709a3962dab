//! Test and identification input signals (pure functions of time).

use std::f64::consts::TAU;

/// The paper's identification input: a symmetric sawtooth (triangle) between `low` and `high`
/// at `freq_hz`, starting at `low` and rising, so the record starts from rest.
pub fn sawtooth(t_s: f64, freq_hz: f64, low: f64, high: f64) -> f64 {
    let phase = (t_s * freq_hz).rem_euclid(1.0);
    let tri = 1.0 - (2.0 * phase - 1.0).abs(); // 0 → 1 → 0 over one period
    low + (high - low) * tri
}

/// A held-out input with decaying amplitude and minor loops: two cosines with incommensurate
/// frequencies under an envelope that decays from 1 toward `floor`. It is exactly `low` at
/// `t = 0` (starts from rest) and stays within `[low, high]`.
pub fn multisine(t_s: f64, low: f64, high: f64, decay_s: f64, floor: f64) -> f64 {
    let env = floor + (1.0 - floor) * (-t_s / decay_s).exp();
    let shape = 0.5 - 0.3 * (TAU * 0.2 * t_s).cos() - 0.2 * (TAU * 1.1 * t_s).cos();
    low + (high - low) * env * shape
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sawtooth_spans_its_range_and_starts_low() {
        assert_eq!(sawtooth(0.0, 0.5, 0.0, 100.0), 0.0);
        assert!((sawtooth(1.0, 0.5, 0.0, 100.0) - 100.0).abs() < 1e-9);
        assert!((sawtooth(2.0, 0.5, 0.0, 100.0)).abs() < 1e-9);
        assert!((sawtooth(0.5, 0.5, 0.0, 100.0) - 50.0).abs() < 1e-9);
    }

    #[test]
    fn multisine_starts_from_rest_and_stays_in_range() {
        assert!(multisine(0.0, 0.0, 100.0, 8.0, 0.3).abs() < 1e-12);
        for k in 0..100_000 {
            let v = multisine(k as f64 * 1e-3, 0.0, 100.0, 8.0, 0.3);
            assert!((0.0..=100.0).contains(&v));
        }
    }
}
