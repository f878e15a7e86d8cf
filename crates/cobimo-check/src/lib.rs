//! cobimo-check: config validation as one mechanism. Every config struct derives
//! [`Validate`] and declares the range of each field, and its relations to the others,
//! beside the field (`#[garde(custom(rule::at_least(1)))]`); [`check`] runs them all and
//! turns the failures into one line that names each field by its dot path and where its
//! value came from: the file and line, the `--set` that gave it, or the default.
//!
//! Crate map:
//! - [`rule`]: the rules fields declare (counts, rates, fractions, finite floats, relations).
//! - [`Origin`], [`check`], [`Invalid`]: sources of values and the one error.

pub mod rule;

use std::fmt;
use std::path::{Path, PathBuf};

pub use garde::Validate;

/// Where a config's values came from, to name the source of a bad one.
#[derive(Debug, Clone, Default)]
pub struct Origin {
    /// The config file and its text, if the config was read from one.
    file: Option<(PathBuf, String)>,
    /// `key=value` overrides, in the order applied.
    sets: Vec<String>,
    /// What a value given by neither came from ("default", "flag or default").
    fallback: &'static str,
}

impl Origin {
    /// Values from a TOML file, then `sets`; the rest are defaults.
    pub fn file(path: &Path, text: &str, sets: &[String]) -> Origin {
        Origin {
            file: Some((path.to_path_buf(), text.to_string())),
            sets: sets.to_vec(),
            fallback: "default",
        }
    }

    /// Values a command built from its flags and defaults, then `sets`.
    pub fn flags(sets: &[String]) -> Origin {
        Origin {
            file: None,
            sets: sets.to_vec(),
            fallback: "flag or default",
        }
    }

    /// Where the value at `path` (`rollout.k1`, `learner.cql.hidden[0]`) came from.
    pub fn source_of(&self, path: &str) -> String {
        let covers = |key: &str| {
            path == key
                || path.starts_with(&format!("{key}."))
                || path.starts_with(&format!("{key}["))
        };
        if let Some(set) = self
            .sets
            .iter()
            .rev()
            .find(|s| s.split_once('=').is_some_and(|(k, _)| covers(k)))
        {
            return format!("--set {set}");
        }
        if let Some((file, text)) = &self.file
            && let Some(line) = line_of(text, path)
        {
            return format!("{}:{line}", file.display());
        }
        self.fallback.to_string()
    }
}

/// The 1-based line of the value at a dot path in a TOML text, if the text sets it (the
/// nearest enclosing table's line where the path goes into an array or a missing key).
fn line_of(text: &str, path: &str) -> Option<usize> {
    let table = toml::de::DeTable::parse(text).ok()?;
    let mut span = None;
    let mut current = table.get_ref();
    let keys: Vec<&str> = path
        .split(['.', '['])
        .filter(|k| !k.is_empty() && !k.ends_with(']'))
        .collect();
    for key in keys {
        let (_, value) = current.iter().find(|(k, _)| k.get_ref().as_ref() == key)?;
        span = Some(value.span());
        match value.get_ref() {
            toml::de::DeValue::Table(t) => current = t,
            _ => break,
        }
    }
    let start = span?.start;
    Some(text[..start.min(text.len())].matches('\n').count() + 1)
}

/// The fields of a config that failed their rules, each with its path, the rule's message
/// and the value's source; displayed as one line.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    pub fields: Vec<FieldError>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    /// Dot path from the config's root (`rollout.size`).
    pub path: String,
    pub message: String,
    /// `file.toml:12`, `--set rollout.size=0`, `default`.
    pub source: String,
}

impl fmt::Display for Invalid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.fields.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "{}: {} ({})", e.path, e.message, e.source)?;
        }
        Ok(())
    }
}

impl std::error::Error for Invalid {}

/// Runs every rule of `config`; the failures, with their sources, as one error.
pub fn check<T: Validate<Context = ()>>(config: &T, origin: &Origin) -> Result<(), Invalid> {
    match config.validate() {
        Ok(()) => Ok(()),
        Err(report) => Err(Invalid {
            fields: report
                .iter()
                .map(|(path, error)| {
                    let path = path.to_string();
                    FieldError {
                        source: origin.source_of(&path),
                        message: error.message().to_string(),
                        path,
                    }
                })
                .collect(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Validate)]
    struct Inner {
        #[garde(custom(rule::at_least(1)))]
        steps: usize,
        #[garde(custom(rule::positive))]
        rate: f64,
    }

    #[derive(Validate)]
    struct Outer {
        #[garde(dive)]
        inner: Inner,
        #[garde(inner(custom(rule::at_least(1))))]
        hidden: Vec<usize>,
        #[garde(custom(rule::at_most(self.members, "members")))]
        elites: usize,
        #[garde(skip)]
        members: usize,
    }

    fn outer(steps: usize, rate: f64, hidden: Vec<usize>, elites: usize) -> Outer {
        Outer {
            inner: Inner { steps, rate },
            hidden,
            elites,
            members: 7,
        }
    }

    #[test]
    fn a_valid_config_passes() {
        assert!(check(&outer(1, 1e-3, vec![8], 7), &Origin::default()).is_ok());
    }

    #[test]
    fn each_failure_names_its_path_and_source() {
        let text = "elites = 9\n\n[inner]\nsteps = 0\nrate = nan\n";
        let origin = Origin::file(Path::new("x.toml"), text, &["hidden=[4,0]".into()]);
        let err = check(&outer(0, f64::NAN, vec![4, 0], 9), &origin).unwrap_err();
        let got: Vec<(&str, &str)> = err
            .fields
            .iter()
            .map(|e| (e.path.as_str(), e.source.as_str()))
            .collect();
        assert_eq!(
            got,
            [
                ("elites", "x.toml:1"),
                ("hidden[1]", "--set hidden=[4,0]"),
                ("inner.rate", "x.toml:5"),
                ("inner.steps", "x.toml:4"),
            ]
        );
        let line = err.to_string();
        assert!(!line.contains('\n'), "{line}");
        assert!(
            line.contains("inner.steps: must be at least 1, got 0 (x.toml:4)"),
            "{line}"
        );
        assert!(
            line.contains("elites: must be at most 7 (members), got 9"),
            "{line}"
        );
        assert!(
            line.contains("inner.rate: must be finite, got NaN"),
            "{line}"
        );
    }

    #[test]
    fn values_nobody_gave_are_the_fallbacks() {
        let err = check(&outer(0, 1.0, vec![1], 1), &Origin::flags(&[])).unwrap_err();
        assert_eq!(err.fields[0].source, "flag or default");
        let origin = Origin::file(Path::new("x.toml"), "[inner]\nrate = 1.0\n", &[]);
        let err = check(&outer(0, 1.0, vec![1], 1), &origin).unwrap_err();
        assert_eq!(err.fields[0].source, "default");
    }

    #[test]
    fn dotted_keys_and_inline_tables_are_found() {
        assert_eq!(line_of("a = 1\ninner.steps = 0\n", "inner.steps"), Some(2));
        assert_eq!(
            line_of("a = 1\n\ninner = { steps = 0 }\n", "inner.steps"),
            Some(3)
        );
        assert_eq!(line_of("hidden = [\n  1,\n  0,\n]\n", "hidden[1]"), Some(1));
        assert_eq!(line_of("a = 1\n", "b"), None);
        assert_eq!(line_of("not toml = = =", "a"), None);
    }
}
