//! Range checks shared by the parameter sections' `validate`: each error names the key it
//! rejects (relative to its section; the configuration adds the section's path).

/// `x.clamp(lo, hi)` for bounds already known to be ordered (`lo <= hi`, not NaN): the same
/// comparisons and result for every `x` (NaN stays NaN), without `f64::clamp`'s check of the
/// bounds, which the control loop's per-tick clamps would otherwise pay each time.
#[inline(always)]
pub fn clamp_ordered(x: f64, lo: f64, hi: f64) -> f64 {
    let x = if x < lo { lo } else { x };
    if x > hi {
        hi
    } else {
        x
    }
}

/// The largest magnitude a parameter may have: beyond it a value in its SI unit is a slip of
/// the keyboard (a stiff wall is 1e7 N/m), and products of such values overflow the analysis
/// (1e300 N/m made `teleop stability` run without end).
pub const MAX_MAGNITUDE: f64 = 1e12;

/// A value as typed, near enough: `1e-300`, not its 300 digits.
pub fn shown(v: f64) -> String {
    if v != 0.0 && v.is_finite() && !(1e-4..1e9).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        v.to_string()
    }
}

/// The longest one-way delay (s) anything takes (`--delay`, `[teleop] t1_s`/`t2_s`, a sweep's
/// `delay_s`): the delay lines hold every message in flight, so 1e6 s exhausted the memory.
pub const MAX_DELAY_S: f64 = 60.0;

/// Every value is a delay within 0 … [`MAX_DELAY_S`] seconds.
pub fn delays(items: &[(&str, f64)]) -> Result<(), String> {
    match items
        .iter()
        .find(|(_, v)| !(v.is_finite() && (0.0..=MAX_DELAY_S).contains(v)))
    {
        Some((k, v)) => Err(format!(
            "{k} = {}: delays must be within 0 … {MAX_DELAY_S} s",
            shown(*v)
        )),
        None => Ok(()),
    }
}

/// The range of a control loop's rate (Hz): a slower master is no haptic loop, and the rates'
/// ratio sets the simulator's inner loop (1e-300 Hz made it run without end); no node's loop
/// keeps a period under 10 µs.
pub const CONTROL_RATE_HZ: (f64, f64) = (10.0, 100_000.0);

/// A control loop's rate within [`CONTROL_RATE_HZ`].
pub fn control_rate(k: &str, v: f64) -> Result<(), String> {
    let (lo, hi) = CONTROL_RATE_HZ;
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(format!("{k} = {}: must be within {lo} … {hi} Hz", shown(v)))
    }
}

/// The error of a value above [`MAX_MAGNITUDE`], if it is one.
fn too_large(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| v.abs() > MAX_MAGNITUDE) {
        Some((k, v)) => Err(format!(
            "{k} = {v:e}: beyond ±{MAX_MAGNITUDE:e}, not a physical value in its unit"
        )),
        None => Ok(()),
    }
}

/// Every value is a finite number above zero (and at most [`MAX_MAGNITUDE`]). A subnormal
/// (below `f64::MIN_POSITIVE`, 1e-320 say) is refused too: its reciprocal is infinite, and
/// a simulation with such an inertia went NaN.
pub fn positive(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| !(v.is_normal() && *v > 0.0)) {
        Some((k, v)) if *v > 0.0 && v.is_finite() => Err(format!(
            "{k} = {v:e}: must be a positive number of at least {:e}",
            f64::MIN_POSITIVE
        )),
        Some((k, v)) => Err(format!("{k} = {v}: must be a positive number")),
        None => too_large(items),
    }
}

/// Every value is a finite number, zero or above (and at most [`MAX_MAGNITUDE`]).
pub fn non_negative(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
        Some((k, v)) => Err(format!("{k} = {v}: must be a non-negative number")),
        None => too_large(items),
    }
}

/// Every value is a finite number (of magnitude at most [`MAX_MAGNITUDE`]).
pub fn finite(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| !v.is_finite()) {
        Some((k, v)) => Err(format!("{k} = {v}: must be a finite number")),
        None => too_large(items),
    }
}

/// Prefixes a section's error with its path in the file (`master.device.` + `inertia_kg_m2 …`).
pub fn in_section<T>(section: &str, r: Result<T, String>) -> Result<T, String> {
    r.map_err(|e| format!("{section}.{e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_check_names_the_first_bad_key() {
        assert!(positive(&[("a", 1.0), ("b", 2.0)]).is_ok());
        assert_eq!(
            positive(&[("a", 1.0), ("b", 0.0)]).unwrap_err(),
            "b = 0: must be a positive number"
        );
        assert_eq!(
            positive(&[("inertia_kg_m2", 1e-320)]).unwrap_err(),
            "inertia_kg_m2 = 1e-320: must be a positive number of at least 2.2250738585072014e-308"
        );
        assert!(non_negative(&[("a", 0.0)]).is_ok());
        assert!(non_negative(&[("a", -1.0)])
            .unwrap_err()
            .starts_with("a = -1"));
        assert!(finite(&[("a", f64::NAN)])
            .unwrap_err()
            .starts_with("a = NaN"));
        // A value no unit makes physical is refused by every check, not only the positive one.
        for check in [positive, non_negative, finite] {
            assert!(check(&[("a", 1e12)]).is_ok());
            let e = check(&[("a", 1.0), ("k", 1e300)]).unwrap_err();
            assert!(e.starts_with("k = 1e300: beyond"), "{e}");
        }
        assert!(finite(&[("a", -1e13)])
            .unwrap_err()
            .starts_with("a = -1e13"));
        assert!(delays(&[("t1_s", 0.0), ("t2_s", 60.0)]).is_ok());
        for bad in [1e6, -0.1, f64::NAN, f64::INFINITY] {
            let e = delays(&[("t1_s", 0.8), ("t2_s", bad)]).unwrap_err();
            assert!(e.starts_with("t2_s = ") && e.contains("0 … 60 s"), "{e}");
        }
        assert_eq!(
            in_section::<()>("teleop", Err("kf = -1".into())).unwrap_err(),
            "teleop.kf = -1"
        );
    }
}
