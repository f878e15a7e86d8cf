//! The rules config fields declare: `#[garde(custom(rule::positive))]`, or for rules with
//! arguments `#[garde(custom(rule::at_least(1)))]`; `inner(custom(..))` applies one to each
//! element of a `Vec` or to the value of an `Option`. Floats are checked finite first: a
//! comparison with NaN is false, so a bare range would let it through.

use std::fmt::Display;

use garde::Error;

/// A float a rule can check (f32 and f64).
pub trait Real: Copy + Display + Into<f64> {}
impl Real for f32 {}
impl Real for f64 {}

fn finite_f64<T: Real>(v: &T) -> Result<f64, Error> {
    let x: f64 = (*v).into();
    if x.is_finite() {
        Ok(x)
    } else {
        Err(Error::new(format!("must be finite, got {v}")))
    }
}

/// Any finite value.
pub fn finite<T: Real>(v: &T, _: &()) -> garde::Result {
    finite_f64(v).map(|_| ())
}

/// Finite and > 0: learning rates, temperatures, weights that divide.
pub fn positive<T: Real>(v: &T, _: &()) -> garde::Result {
    match finite_f64(v)? {
        x if x > 0.0 => Ok(()),
        _ => Err(Error::new(format!("must be positive, got {v}"))),
    }
}

/// Finite and ≥ 0: noise scales, penalty weights, margins.
pub fn non_negative<T: Real>(v: &T, _: &()) -> garde::Result {
    match finite_f64(v)? {
        x if x >= 0.0 => Ok(()),
        _ => Err(Error::new(format!("must be at least 0, got {v}"))),
    }
}

/// In [0, 1]: ratios, discount factors, Polyak rates.
pub fn fraction<T: Real>(v: &T, _: &()) -> garde::Result {
    match finite_f64(v)? {
        x if (0.0..=1.0).contains(&x) => Ok(()),
        _ => Err(Error::new(format!("must be in [0, 1], got {v}"))),
    }
}

/// In (0, 1): a holdout share, where both ends leave one side empty.
pub fn open_fraction<T: Real>(v: &T, _: &()) -> garde::Result {
    match finite_f64(v)? {
        x if x > 0.0 && x < 1.0 => Ok(()),
        _ => Err(Error::new(format!("must be in (0, 1), got {v}"))),
    }
}

/// At least `min`: counts where zero is meaningless.
pub fn at_least<T: PartialOrd + Display>(min: T) -> impl FnOnce(&T, &()) -> garde::Result {
    move |v, _| {
        if *v >= min {
            Ok(())
        } else {
            Err(Error::new(format!("must be at least {min}, got {v}")))
        }
    }
}

/// In `lo..=hi`.
pub fn between<T: PartialOrd + Display>(lo: T, hi: T) -> impl FnOnce(&T, &()) -> garde::Result {
    move |v, _| {
        if *v >= lo && *v <= hi {
            Ok(())
        } else {
            Err(Error::new(format!("must be in {lo}..={hi}, got {v}")))
        }
    }
}

/// At most another field's value (`what` names it): elites ≤ members.
pub fn at_most<T: PartialOrd + Display>(
    max: T,
    what: &'static str,
) -> impl FnOnce(&T, &()) -> garde::Result {
    move |v, _| {
        if *v <= max {
            Ok(())
        } else {
            Err(Error::new(format!(
                "must be at most {max} ({what}), got {v}"
            )))
        }
    }
}

/// Greater than another field's value (`what` names it): max_logvar_init > min_logvar_init.
pub fn above<T: Real>(min: T, what: &'static str) -> impl FnOnce(&T, &()) -> garde::Result {
    move |v, _| {
        if finite_f64(v)? > min.into() {
            Ok(())
        } else {
            Err(Error::new(format!("must exceed {min} ({what}), got {v}")))
        }
    }
}

/// Exactly `len` entries (`what` says why).
pub fn len_is<T>(len: usize, what: String) -> impl FnOnce(&[T], &()) -> garde::Result {
    move |v, _| {
        if v.len() == len {
            Ok(())
        } else {
            Err(Error::new(format!("has {} entries; {what}", v.len())))
        }
    }
}

/// Not empty: layer lists.
pub fn not_empty<T>(v: &[T], _: &()) -> garde::Result {
    if v.is_empty() {
        Err(Error::new("must not be empty"))
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_must_be_finite_before_any_range() {
        for rule in [finite, positive, non_negative, fraction, open_fraction] {
            assert!(rule(&f64::NAN, &()).is_err());
            assert!(rule(&f64::INFINITY, &()).is_err());
        }
        for rule in [finite, positive, non_negative, fraction, open_fraction] {
            assert!(rule(&f32::NEG_INFINITY, &()).is_err());
        }
    }

    #[test]
    fn the_ends_of_each_range() {
        assert!(positive(&0.0f64, &()).is_err() && positive(&1e-30f64, &()).is_ok());
        assert!(non_negative(&-1e-30f32, &()).is_err() && non_negative(&0.0f32, &()).is_ok());
        assert!(fraction(&0.0, &()).is_ok() && fraction(&1.0, &()).is_ok());
        assert!(fraction(&1.0001, &()).is_err());
        assert!(open_fraction(&0.0, &()).is_err() && open_fraction(&1.0, &()).is_err());
        assert!(open_fraction(&0.5, &()).is_ok());
        assert!(at_least(1usize)(&0, &()).is_err() && at_least(1usize)(&1, &()).is_ok());
        assert!(between(1u32, 3)(&4, &()).is_err() && between(1u32, 3)(&3, &()).is_ok());
        assert!(at_most(5usize, "members")(&6, &()).is_err());
        assert!(above(-10.0f32, "min")(&-10.0, &()).is_err());
        assert!(above(-10.0f32, "min")(&0.5, &()).is_ok());
        assert!(len_is::<f64>(2, "two".into())(&[1.0], &()).is_err());
        assert!(not_empty::<usize>(&[], &()).is_err());
    }

    #[test]
    fn messages_show_the_value() {
        let e = at_least(1usize)(&0, &()).unwrap_err();
        assert_eq!(e.message(), "must be at least 1, got 0");
        let e = positive(&-2.5f64, &()).unwrap_err();
        assert_eq!(e.message(), "must be positive, got -2.5");
    }
}
