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

/// The error of a value above [`MAX_MAGNITUDE`], if it is one.
fn too_large(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| v.abs() > MAX_MAGNITUDE) {
        Some((k, v)) => Err(format!(
            "{k} = {v:e}: beyond ±{MAX_MAGNITUDE:e}, not a physical value in its unit"
        )),
        None => Ok(()),
    }
}

/// Every value is a finite number above zero (and at most [`MAX_MAGNITUDE`]).
pub fn positive(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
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
        assert_eq!(
            in_section::<()>("teleop", Err("kf = -1".into())).unwrap_err(),
            "teleop.kf = -1"
        );
    }
}
