//! JSON as Python's `json.dump` writes it: with bare `Infinity`, `-Infinity` and `NaN`,
//! which strict JSON (and serde_json) refuses. Minari's `metadata.json` has them wherever a
//! space is unbounded.

use serde_json::Value;

/// Stand-ins that serde_json parses; [`finite`] maps them back to "no value".
const POS_INF: &str = "1.7976931348623157e308";
const NEG_INF: &str = "-1.7976931348623157e308";

/// Parses JSON that may contain Python's non-finite literals outside strings. Infinities
/// become ±`f64::MAX`, `NaN` becomes `null`; string contents are left alone.
pub fn parse(text: &str) -> serde_json::Result<Value> {
    let mut out = String::with_capacity(text.len());
    let mut in_string = false;
    let mut escaped = false;
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            out.push(c);
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                in_string = false;
            }
            rest = &rest[c.len_utf8()..];
            continue;
        }
        let replaced = [
            ("-Infinity", NEG_INF),
            ("Infinity", POS_INF),
            ("NaN", "null"),
        ]
        .iter()
        .find(|(lit, _)| rest.starts_with(lit));
        if let Some((lit, with)) = replaced {
            out.push_str(with);
            rest = &rest[lit.len()..];
            continue;
        }
        if c == '"' {
            in_string = true;
        }
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    serde_json::from_str(&out)
}

/// A number that is finite and not one of the infinity stand-ins.
pub fn finite(v: &Value) -> Option<f64> {
    v.as_f64().filter(|x| x.is_finite() && x.abs() < f64::MAX)
}
