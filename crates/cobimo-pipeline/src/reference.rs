//! The configuration reference (`docs/configuration.md`): every field of [`RunConfig`],
//! with its type, default and documentation, generated from the config types themselves
//! (their JSON Schema, by schemars, which carries each field's doc comment and default).
//! A test keeps the committed page equal to what this writes.

use std::fmt::Write as _;

use serde_json::{Map, Value};

use crate::config::RunConfig;

/// The reference page as Markdown: one section per table of the config, one row per field.
pub fn config_reference() -> String {
    let schema = serde_json::to_value(schemars::schema_for!(RunConfig)).expect("a schema");
    let defs = schema["$defs"].as_object().cloned().unwrap_or_default();
    let mut sections = Vec::new();
    walk(&schema, &defs, "", &mut sections);
    let mut md = String::from(
        "# Configuration reference\n\n\
         Every field a run config (`cobimo run CONFIG.toml`, `--set a.b=v`) takes, table by \
         table, with its type and default; the text is the field's documentation in the \
         code, which names the default's source (the paper, else the reference code). A \
         field left out takes its default. `cargo test` checks this page against the config \
         types; `COBIMO_WRITE_DOCS=1 cargo test -p cobimo-pipeline --test docs` rewrites it.\n",
    );
    for (path, about, rows) in sections {
        let title = if path.is_empty() {
            "The run".to_string()
        } else {
            format!("`[{path}]`")
        };
        write!(md, "\n## {title}\n\n").unwrap();
        if !about.is_empty() {
            write!(md, "{about}\n\n").unwrap();
        }
        md.push_str("| field | type | default | meaning |\n| --- | --- | --- | --- |\n");
        for (key, ty, default, doc) in rows {
            writeln!(md, "| `{key}` | {ty} | {default} | {doc} |").unwrap();
        }
    }
    md
}

/// A section: its dot path, its type's documentation, and (field, type, default, meaning)
/// rows.
type Section = (String, String, Vec<(String, String, String, String)>);

/// The object schema a property refers to, directly or through an `Option`.
fn object_of<'a>(prop: &'a Value, defs: &'a Map<String, Value>) -> Option<&'a Value> {
    let target = |v: &'a Value| -> Option<&'a Value> {
        let name = v["$ref"].as_str()?.strip_prefix("#/$defs/")?;
        defs.get(name).filter(|d| d.get("properties").is_some())
    };
    target(prop).or_else(|| prop["anyOf"].as_array()?.iter().find_map(target))
}

fn walk(schema: &Value, defs: &Map<String, Value>, path: &str, out: &mut Vec<Section>) {
    let Some(props) = schema["properties"].as_object() else {
        return;
    };
    let about = cell(schema["description"].as_str().unwrap_or(""));
    let mut rows = Vec::new();
    let mut nested = Vec::new();
    for (name, prop) in props {
        let full = if path.is_empty() {
            name.clone()
        } else {
            format!("{path}.{name}")
        };
        if let Some(obj) = object_of(prop, defs) {
            nested.push((full, obj));
            continue;
        }
        rows.push((
            name.clone(),
            type_of(prop, defs),
            match prop.get("default") {
                None => "–".into(),
                Some(Value::Null) => "none".into(),
                Some(d) => format!("`{d}`"),
            },
            cell(prop["description"].as_str().unwrap_or("")),
        ));
    }
    out.push((path.to_string(), about, rows));
    for (full, obj) in nested {
        walk(obj, defs, &full, out);
    }
}

/// A field's type in TOML's words: integer, float, string, one of the listed values, a
/// list of …, "or none" for an optional one.
fn type_of(prop: &Value, defs: &Map<String, Value>) -> String {
    if let Some(name) = prop["$ref"]
        .as_str()
        .and_then(|r| r.strip_prefix("#/$defs/"))
    {
        return defs
            .get(name)
            .map_or(name.to_string(), |d| type_of(d, defs));
    }
    if let Some(alts) = prop["anyOf"].as_array().or(prop["oneOf"].as_array()) {
        let parts: Vec<String> = alts
            .iter()
            .filter(|a| a["type"] != "null")
            .map(|a| type_of(a, defs))
            .collect();
        let optional = alts.iter().any(|a| a["type"] == "null");
        let joined = parts.join(" or ");
        return if optional {
            format!("{joined} or none")
        } else {
            joined
        };
    }
    if let Some(values) = prop["enum"].as_array() {
        return values
            .iter()
            .map(|v| format!("`{}`", v.as_str().map_or(v.to_string(), str::to_string)))
            .collect::<Vec<_>>()
            .join(", ");
    }
    if let Some(c) = prop.get("const") {
        return format!("`{}`", c.as_str().map_or(c.to_string(), str::to_string));
    }
    let base = |t: &str| match t {
        "integer" => "integer".to_string(),
        "number" => "float".to_string(),
        "boolean" => "bool".to_string(),
        "string" => "string".to_string(),
        "array" => match prop.get("items") {
            Some(items) => format!("list of {}", type_of(items, defs)),
            None => "list".to_string(),
        },
        "object" => "table".to_string(),
        other => other.to_string(),
    };
    match &prop["type"] {
        Value::String(t) => base(t),
        Value::Array(ts) => {
            let named: Vec<String> = ts
                .iter()
                .filter_map(Value::as_str)
                .filter(|t| *t != "null")
                .map(base)
                .collect();
            let optional = ts.iter().any(|t| t == "null");
            format!(
                "{}{}",
                named.join(" or "),
                if optional { " or none" } else { "" }
            )
        }
        _ => "any".to_string(),
    }
}

/// Doc text as one table cell: lines joined, pipes escaped.
fn cell(doc: &str) -> String {
    doc.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .replace('|', "\\|")
}
