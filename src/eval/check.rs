//! Validation of external inputs: sizes, emptiness, finiteness.

use super::{EvalError, Result};

/// `width · height`, or [`EvalError::Empty`] when either is zero.
pub(crate) fn pixel_count(what: &'static str, width: usize, height: usize) -> Result<usize> {
    match width.checked_mul(height) {
        Some(0) => Err(EvalError::Empty { what }),
        Some(n) => Ok(n),
        None => Err(EvalError::Invalid {
            what,
            reason: format!("{width}×{height} overflows"),
        }),
    }
}

/// [`EvalError::SizeMismatch`] unless `got == expected`.
pub(crate) fn len(what: &'static str, got: usize, expected: usize) -> Result<()> {
    if got == expected {
        Ok(())
    } else {
        Err(EvalError::SizeMismatch {
            what,
            expected,
            got,
        })
    }
}

/// [`EvalError::NonFinite`] at the first NaN or infinity.
pub(crate) fn finite(what: &'static str, values: &[f32]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EvalError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// [`EvalError::NonFinite`] at the first NaN or infinity among the pixels where `mask` is
/// true (all pixels without a mask).
pub(crate) fn finite_where(
    what: &'static str,
    values: &[f32],
    mask: Option<&[bool]>,
) -> Result<()> {
    match mask {
        None => finite(what, values),
        Some(mask) => match values
            .iter()
            .zip(mask)
            .position(|(v, &m)| m && !v.is_finite())
        {
            Some(index) => Err(EvalError::NonFinite { what, index }),
            None => Ok(()),
        },
    }
}

/// [`EvalError::NonFinite`] unless every element of every value is finite (f64 scalars).
pub(crate) fn finite_f64(what: &'static str, values: impl IntoIterator<Item = f64>) -> Result<()> {
    match values.into_iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EvalError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// [`EvalError::Invalid`] unless `value` is finite and `>= 0`.
pub(crate) fn non_negative(what: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(EvalError::Invalid {
            what,
            reason: format!("must be finite and non-negative, got {value}"),
        })
    }
}

/// [`EvalError::Invalid`] unless `value` is finite and `> 0`.
pub(crate) fn positive(what: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(EvalError::Invalid {
            what,
            reason: format!("must be finite and positive, got {value}"),
        })
    }
}
