//! Parquet files of transitions: one schema function, one writer, one reader.
//!
//! Columns: `observations`, `actions`, `next_observations` as `FixedSizeList<Float32>`,
//! `rewards` Float32, `terminals` and `timeouts` Boolean, `episode` and `step` Int64 where
//! known, then extra columns in name order. The facts about the table (kind, environment,
//! dimensions, source, reference scores) are the file's key-value metadata under `cobimo.`,
//! which pyarrow, polars and DuckDB (`parquet_kv_metadata`) all show.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int32Array, Int64Array,
    LargeStringArray, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::dataset::{Column, Dataset, DatasetMeta, TableKind};
use crate::error::{DataError, IoContext, Result};

/// Version of the table layout; a reader refuses files from a newer one.
pub const SCHEMA_VERSION: u32 = 1;
const PREFIX: &str = "cobimo.";
const ROWS_PER_GROUP: usize = 1 << 16;
const FIXED: &[&str] = &[
    "observations",
    "actions",
    "next_observations",
    "rewards",
    "terminals",
    "timeouts",
    "episode",
    "step",
];

fn vector_type(dim: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("item", DataType::Float32, false)),
        dim as i32,
    )
}

fn column_type(col: &Column) -> DataType {
    match col {
        Column::F32 { dim: 0, .. } => DataType::Float32,
        Column::F32 { dim, .. } => vector_type(*dim),
        Column::I64(_) => DataType::Int64,
        Column::Utf8(_) => DataType::Utf8,
    }
}

/// The Arrow schema of a dataset's table.
pub fn schema(ds: &Dataset) -> Schema {
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let mut fields = vec![
        Field::new("observations", vector_type(od), false),
        Field::new("actions", vector_type(ad), false),
        Field::new("next_observations", vector_type(od), false),
        Field::new("rewards", DataType::Float32, false),
        Field::new("terminals", DataType::Boolean, false),
        Field::new("timeouts", DataType::Boolean, false),
    ];
    if ds.episode.is_some() {
        fields.push(Field::new("episode", DataType::Int64, false));
    }
    if ds.step.is_some() {
        fields.push(Field::new("step", DataType::Int64, false));
    }
    for (name, col) in &ds.extra {
        fields.push(Field::new(name, column_type(col), false));
    }
    Schema::new(fields)
}

/// The `cobimo.*` key-value metadata of a table.
pub fn metadata(meta: &DatasetMeta) -> BTreeMap<String, String> {
    let mut kv = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        kv.insert(format!("{PREFIX}{k}"), v);
    };
    put("schema_version", SCHEMA_VERSION.to_string());
    put("kind", meta.kind.as_str().to_string());
    put("env", meta.env.clone());
    put("obs_dim", meta.obs_dim.to_string());
    put("act_dim", meta.act_dim.to_string());
    put("source", meta.source.clone());
    if let Some(v) = meta.ref_min_score {
        put("ref_min_score", v.to_string());
    }
    if let Some(v) = meta.ref_max_score {
        put("ref_max_score", v.to_string());
    }
    for (k, v) in &meta.extra {
        put(&format!("extra.{k}"), v.clone());
    }
    kv
}

fn vectors(values: &[f32], dim: usize) -> ArrayRef {
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    let values = Arc::new(Float32Array::from(values.to_vec()));
    Arc::new(FixedSizeListArray::new(item, dim as i32, values, None))
}

fn batch(ds: &Dataset, schema: &Arc<Schema>, lo: usize, hi: usize) -> RecordBatch {
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let mut cols: Vec<ArrayRef> = vec![
        vectors(&ds.observations[lo * od..hi * od], od),
        vectors(&ds.actions[lo * ad..hi * ad], ad),
        vectors(&ds.next_observations[lo * od..hi * od], od),
        Arc::new(Float32Array::from(ds.rewards[lo..hi].to_vec())),
        Arc::new(BooleanArray::from(ds.terminals[lo..hi].to_vec())),
        Arc::new(BooleanArray::from(ds.timeouts[lo..hi].to_vec())),
    ];
    for c in [&ds.episode, &ds.step].into_iter().flatten() {
        cols.push(Arc::new(Int64Array::from(c[lo..hi].to_vec())));
    }
    for col in ds.extra.values() {
        cols.push(match col {
            Column::F32 { dim: 0, values } => Arc::new(Float32Array::from(values[lo..hi].to_vec())),
            Column::F32 { dim, values } => vectors(&values[lo * dim..hi * dim], *dim),
            Column::I64(v) => Arc::new(Int64Array::from(v[lo..hi].to_vec())),
            Column::Utf8(v) => Arc::new(StringArray::from(v[lo..hi].to_vec())),
        });
    }
    RecordBatch::try_new(schema.clone(), cols)
        .expect("columns match the schema they were built from")
}

/// Writes a dataset atomically (temporary sibling, fsync, rename): a reader never sees a
/// half-written file, and a failure leaves any previous file in place. The dataset is
/// validated first.
pub fn write_parquet(ds: &Dataset, path: &Path) -> Result<()> {
    ds.validate().map_err(|e| e.in_file(path))?;
    let schema = Arc::new(schema(ds));
    let kv: Vec<KeyValue> = metadata(&ds.meta)
        .into_iter()
        .map(|(k, v)| KeyValue::new(k, v))
        .collect();
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(1).expect("valid level"),
        ))
        .set_max_row_group_row_count(Some(ROWS_PER_GROUP))
        .set_key_value_metadata(Some(kv))
        .build();
    cobimo_store::write_atomic(path, |file| {
        let mut w = ArrowWriter::try_new(file, schema.clone(), Some(props))
            .map_err(std::io::Error::other)?;
        for lo in (0..ds.len()).step_by(ROWS_PER_GROUP) {
            let hi = (lo + ROWS_PER_GROUP).min(ds.len());
            w.write(&batch(ds, &schema, lo, hi))
                .map_err(std::io::Error::other)?;
        }
        w.close().map_err(std::io::Error::other)?;
        Ok(())
    })
    .map_err(|e| match e {
        cobimo_store::StoreError::Io { path, source } => DataError::Io { path, source },
        other => DataError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other(other.to_string()),
        },
    })
}

fn open_builder(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let file = File::open(path).at(path)?;
    ParquetRecordBatchReaderBuilder::try_new(file).map_err(|source| DataError::Parquet {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads the metadata and row count of a file without reading its rows.
pub fn read_parquet_meta(path: &Path) -> Result<(DatasetMeta, usize)> {
    crate::guard::guarded(path, || read_meta_unguarded(path))
}

/// Whether a Parquet file carries cobimo's metadata (`cobimo.schema_version`), i.e. was
/// written by cobimo rather than by another tool.
pub fn has_cobimo_metadata(path: &Path) -> Result<bool> {
    let builder = open_builder(path)?;
    let kv = builder.metadata().file_metadata().key_value_metadata();
    Ok(kv.is_some_and(|v| v.iter().any(|e| e.key == format!("{PREFIX}schema_version"))))
}

fn read_meta_unguarded(path: &Path) -> Result<(DatasetMeta, usize)> {
    let builder = open_builder(path)?;
    let meta = parse_metadata(path, &builder)?;
    let rows = builder.metadata().file_metadata().num_rows() as usize;
    Ok((meta, rows))
}

fn parse_metadata(
    path: &Path,
    builder: &ParquetRecordBatchReaderBuilder<File>,
) -> Result<DatasetMeta> {
    let kv: BTreeMap<String, String> = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|v| {
            v.iter()
                .filter_map(|e| Some((e.key.strip_prefix(PREFIX)?.to_string(), e.value.clone()?)))
                .collect()
        })
        .unwrap_or_default();
    let not_ours = |what: String| DataError::NotOurs {
        path: path.to_path_buf(),
        what,
    };
    let version: u32 = kv
        .get("schema_version")
        .ok_or_else(|| {
            not_ours("not a cobimo table: its metadata has no 'cobimo.schema_version' (import it with `cobimo data import --from parquet`)".into())
        })?
        .parse()
        .map_err(|_| not_ours("metadata 'cobimo.schema_version' is not a number".into()))?;
    if version > SCHEMA_VERSION {
        return Err(not_ours(format!(
            "written with table schema {version}; this cobimo reads up to {SCHEMA_VERSION}"
        )));
    }
    let get = |k: &str| {
        kv.get(k)
            .cloned()
            .ok_or_else(|| not_ours(format!("metadata has no 'cobimo.{k}'")))
    };
    let num = |k: &str| -> Result<usize> {
        get(k)?
            .parse()
            .map_err(|_| not_ours(format!("metadata 'cobimo.{k}' is not a whole number")))
    };
    let opt_f64 = |k: &str| -> Result<Option<f64>> {
        kv.get(k)
            .map(|v| {
                v.parse()
                    .map_err(|_| not_ours(format!("metadata 'cobimo.{k}' is not a number")))
            })
            .transpose()
    };
    let kind = match get("kind")?.as_str() {
        "dataset" => TableKind::Dataset,
        "buffer" => TableKind::Buffer,
        other => {
            return Err(not_ours(format!(
                "metadata 'cobimo.kind' is '{other}', expected dataset or buffer"
            )));
        }
    };
    Ok(DatasetMeta {
        kind,
        env: get("env")?,
        obs_dim: num("obs_dim")?,
        act_dim: num("act_dim")?,
        source: get("source")?,
        ref_min_score: opt_f64("ref_min_score")?,
        ref_max_score: opt_f64("ref_max_score")?,
        extra: kv
            .iter()
            .filter_map(|(k, v)| Some((k.strip_prefix("extra.")?.to_string(), v.clone())))
            .collect(),
    })
}

fn describe(schema: &Schema) -> String {
    schema
        .fields()
        .iter()
        .map(|f| format!("{}: {}", f.name(), f.data_type()))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Reads a dataset or buffer written by [`write_parquet`] (or by any tool that keeps the
/// schema and metadata). The schema is checked against the metadata's dimensions, nulls are
/// refused, and the result is validated (finite values, consistent lengths).
pub fn read_parquet(path: &Path) -> Result<Dataset> {
    crate::guard::guarded(path, || read_unguarded(path))
}

fn read_unguarded(path: &Path) -> Result<Dataset> {
    let builder = open_builder(path)?.with_batch_size(ROWS_PER_GROUP);
    let meta = parse_metadata(path, &builder)?;
    let found = builder.schema().clone();
    let mut expected_fields = vec![
        Field::new("observations", vector_type(meta.obs_dim), false),
        Field::new("actions", vector_type(meta.act_dim), false),
        Field::new("next_observations", vector_type(meta.obs_dim), false),
        Field::new("rewards", DataType::Float32, false),
        Field::new("terminals", DataType::Boolean, false),
        Field::new("timeouts", DataType::Boolean, false),
    ];
    let schema_err = |what: String, expected: &[Field]| DataError::Schema {
        path: path.to_path_buf(),
        what,
        expected: describe(&Schema::new(expected.to_vec())),
        found: describe(&found),
    };
    for want in &expected_fields {
        match found.field_with_name(want.name()) {
            Ok(f) if same_type(f.data_type(), want.data_type()) => {}
            Ok(f) => {
                return Err(schema_err(
                    format!(
                        "column '{}' is {}, expected {}",
                        want.name(),
                        f.data_type(),
                        want.data_type()
                    ),
                    &expected_fields,
                ));
            }
            Err(_) => {
                return Err(schema_err(
                    format!("no column '{}'", want.name()),
                    &expected_fields,
                ));
            }
        }
    }
    for name in ["episode", "step"] {
        if let Ok(f) = found.field_with_name(name)
            && !matches!(f.data_type(), DataType::Int64 | DataType::Int32)
        {
            expected_fields.push(Field::new(name, DataType::Int64, false));
            return Err(schema_err(
                format!("column '{name}' is {}, expected Int64", f.data_type()),
                &expected_fields,
            ));
        }
    }

    let reader = builder.build().map_err(|source| DataError::Parquet {
        path: path.to_path_buf(),
        source,
    })?;
    let mut ds = Dataset::empty(meta);
    let has = |n: &str| found.field_with_name(n).is_ok();
    if has("episode") {
        ds.episode = Some(Vec::new());
    }
    if has("step") {
        ds.step = Some(Vec::new());
    }
    for batch in reader {
        let batch = batch.map_err(|e| DataError::Parquet {
            path: path.to_path_buf(),
            source: e.into(),
        })?;
        let col = |name: &str| batch.column_by_name(name).expect("schema checked above");
        let field_err = |field: &str, what: String| DataError::Field {
            path: path.to_path_buf(),
            field: field.to_string(),
            what,
        };
        let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
        append_vectors(col("observations"), od, &mut ds.observations)
            .map_err(|w| field_err("observations", w))?;
        append_vectors(col("actions"), ad, &mut ds.actions).map_err(|w| field_err("actions", w))?;
        append_vectors(col("next_observations"), od, &mut ds.next_observations)
            .map_err(|w| field_err("next_observations", w))?;
        append_f32(col("rewards"), &mut ds.rewards).map_err(|w| field_err("rewards", w))?;
        append_bool(col("terminals"), &mut ds.terminals).map_err(|w| field_err("terminals", w))?;
        append_bool(col("timeouts"), &mut ds.timeouts).map_err(|w| field_err("timeouts", w))?;
        if let Some(v) = ds.episode.as_mut() {
            append_i64(col("episode"), v).map_err(|w| field_err("episode", w))?;
        }
        if let Some(v) = ds.step.as_mut() {
            append_i64(col("step"), v).map_err(|w| field_err("step", w))?;
        }
        for f in found
            .fields()
            .iter()
            .filter(|f| !FIXED.contains(&f.name().as_str()))
        {
            let name = f.name().clone();
            let array = col(&name);
            let entry = match ds.extra.get_mut(&name) {
                Some(e) => e,
                None => {
                    let empty = match f.data_type() {
                        DataType::Float32 => Column::F32 {
                            dim: 0,
                            values: vec![],
                        },
                        DataType::FixedSizeList(item, n)
                            if item.data_type() == &DataType::Float32 =>
                        {
                            Column::F32 {
                                dim: *n as usize,
                                values: vec![],
                            }
                        }
                        DataType::Int64 | DataType::Int32 => Column::I64(vec![]),
                        DataType::Utf8 | DataType::LargeUtf8 => Column::Utf8(vec![]),
                        other => {
                            return Err(field_err(
                                &name,
                                format!("unsupported column type {other}"),
                            ));
                        }
                    };
                    ds.extra.entry(name.clone()).or_insert(empty)
                }
            };
            match entry {
                Column::F32 { dim: 0, values } => append_f32(array, values),
                Column::F32 { dim, values } => append_vectors(array, *dim, values),
                Column::I64(values) => append_i64(array, values),
                Column::Utf8(values) => append_utf8(array, values),
            }
            .map_err(|w| field_err(&name, w))?;
        }
    }
    if ds.is_empty() {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
        });
    }
    ds.validate().map_err(|e| e.in_file(path))?;
    Ok(ds)
}

/// FixedSizeList types compare by item type and size, not by the item field's name or
/// nullability, which other writers set differently.
fn same_type(a: &DataType, b: &DataType) -> bool {
    match (a, b) {
        (DataType::FixedSizeList(x, n), DataType::FixedSizeList(y, m)) => {
            n == m && x.data_type() == y.data_type()
        }
        _ => a == b,
    }
}

fn no_nulls(a: &dyn Array) -> std::result::Result<(), String> {
    if a.null_count() > 0 {
        Err(format!(
            "{} null values (nulls are not allowed)",
            a.null_count()
        ))
    } else {
        Ok(())
    }
}

fn append_vectors(a: &ArrayRef, dim: usize, out: &mut Vec<f32>) -> std::result::Result<(), String> {
    no_nulls(a.as_ref())?;
    let list = a
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .ok_or("expected FixedSizeList<Float32>")?;
    if list.value_length() as usize != dim {
        return Err(format!(
            "rows have {} values, metadata says {dim}",
            list.value_length()
        ));
    }
    let values = list.values();
    no_nulls(values.as_ref())?;
    let floats = values
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or("expected Float32 items")?;
    let start = if list.is_empty() {
        0
    } else {
        list.value_offset_at(0)
    };
    out.extend_from_slice(&floats.values()[start..start + list.len() * dim]);
    Ok(())
}

fn append_f32(a: &ArrayRef, out: &mut Vec<f32>) -> std::result::Result<(), String> {
    no_nulls(a.as_ref())?;
    let v = a
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or("expected Float32")?;
    out.extend_from_slice(v.values());
    Ok(())
}

fn append_bool(a: &ArrayRef, out: &mut Vec<bool>) -> std::result::Result<(), String> {
    no_nulls(a.as_ref())?;
    let v = a
        .as_any()
        .downcast_ref::<BooleanArray>()
        .ok_or("expected Boolean")?;
    out.extend(v.values().iter());
    Ok(())
}

fn append_i64(a: &ArrayRef, out: &mut Vec<i64>) -> std::result::Result<(), String> {
    no_nulls(a.as_ref())?;
    if let Some(v) = a.as_any().downcast_ref::<Int64Array>() {
        out.extend_from_slice(v.values());
    } else if let Some(v) = a.as_any().downcast_ref::<Int32Array>() {
        out.extend(v.values().iter().map(|&x| x as i64));
    } else {
        return Err("expected Int64".into());
    }
    Ok(())
}

fn append_utf8(a: &ArrayRef, out: &mut Vec<String>) -> std::result::Result<(), String> {
    no_nulls(a.as_ref())?;
    if let Some(v) = a.as_any().downcast_ref::<StringArray>() {
        out.extend(v.iter().map(|s| s.unwrap_or_default().to_string()));
    } else if let Some(v) = a.as_any().downcast_ref::<LargeStringArray>() {
        out.extend(v.iter().map(|s| s.unwrap_or_default().to_string()));
    } else {
        return Err("expected Utf8".into());
    }
    Ok(())
}
