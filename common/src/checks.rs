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

/// Every value is a finite number above zero.
pub fn positive(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
        Some((k, v)) => Err(format!("{k} = {v}: must be a positive number")),
        None => Ok(()),
    }
}

/// Every value is a finite number, zero or above.
pub fn non_negative(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
        Some((k, v)) => Err(format!("{k} = {v}: must be a non-negative number")),
        None => Ok(()),
    }
}

/// Every value is a finite number.
pub fn finite(items: &[(&str, f64)]) -> Result<(), String> {
    match items.iter().find(|(_, v)| !v.is_finite()) {
        Some((k, v)) => Err(format!("{k} = {v}: must be a finite number")),
        None => Ok(()),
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
        assert_eq!(
            in_section::<()>("teleop", Err("kf = -1".into())).unwrap_err(),
            "teleop.kf = -1"
        );
    }
}
