//! # cobimo-onnx
//!
//! A policy's acting network ([`ActingGraph`]) as an ONNX model that onnxruntime, or any
//! ONNX runtime, runs without cobimo: input `obs` `[batch, obs_dim]` float32, output
//! `action` `[batch, act_dim]`, with the observation standardisation, every layer
//! (`Gemm`, then `Relu`, or `Sigmoid` and `Mul` for Swish) and the squash `max_action ·
//! tanh` inside the graph. Opset 17, IR version 8.
//!
//! - [`to_onnx`]: the model's bytes; [`write_onnx`]: the same, written atomically.
//! - `proto.rs`: the few `onnx.proto` messages the model uses, as prost messages.
//!
//! ```
//! use cobimo_cql::{ActingGraph, DenseLayer};
//! let graph = ActingGraph {
//!     obs_dim: 2,
//!     act_dim: 1,
//!     state_norm: None,
//!     layers: vec![DenseLayer { inputs: 2, outputs: 1, weight: vec![0.5, -1.0], bias: vec![0.1] }],
//!     activation: cobimo_nn::Activation::Relu,
//!     max_action: vec![2.0],
//! };
//! let bytes = cobimo_onnx::to_onnx(&graph, &[("cobimo.algo", "bc")]);
//! assert!(!bytes.is_empty());
//! ```

mod proto;

use std::path::Path;

pub use cobimo_cql::ActingGraph;
use cobimo_nn::Activation;
use prost::Message;

use proto::{
    Dimension, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto,
    TensorProto, TensorShapeProto, TensorTypeProto, TypeProto, ValueInfoProto,
};

/// The ONNX IR version and default-domain opset the model declares (onnxruntime ≥ 1.12).
pub const IR_VERSION: i64 = 8;
pub const OPSET: i64 = 17;

fn tensor(name: &str, dims: &[usize], values: &[f32]) -> TensorProto {
    TensorProto {
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: proto::FLOAT,
        float_data: values.to_vec(),
        name: name.into(),
    }
}

fn node(op: &str, inputs: &[&str], output: &str) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        name: output.into(),
        op_type: op.into(),
    }
}

/// A float32 `[batch, width]` value, `batch` symbolic.
fn rows_of(name: &str, width: usize) -> ValueInfoProto {
    let dim = |value: Option<i64>, param: Option<&str>| Dimension {
        dim_value: value,
        dim_param: param.map(str::to_string),
    };
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type: proto::FLOAT,
                shape: Some(TensorShapeProto {
                    dim: vec![dim(None, Some("batch")), dim(Some(width as i64), None)],
                }),
            }),
        }),
    }
}

/// The ONNX model of `graph`, with `metadata` as the model's metadata properties.
pub fn to_onnx(graph: &ActingGraph, metadata: &[(&str, &str)]) -> Vec<u8> {
    let (mut nodes, mut init) = (Vec::new(), Vec::new());
    let mut x = "obs".to_string();
    if let Some(n) = &graph.state_norm {
        init.push(tensor("obs_mean", &[graph.obs_dim], &n.mean));
        init.push(tensor("obs_std", &[graph.obs_dim], &n.std));
        nodes.push(node("Sub", &["obs", "obs_mean"], "obs_centred"));
        nodes.push(node("Div", &["obs_centred", "obs_std"], "obs_standardised"));
        x = "obs_standardised".into();
    }
    for (i, l) in graph.layers.iter().enumerate() {
        let (w, b, z) = (format!("w{i}"), format!("b{i}"), format!("z{i}"));
        init.push(tensor(&w, &[l.inputs, l.outputs], &l.weight));
        init.push(tensor(&b, &[l.outputs], &l.bias));
        nodes.push(node("Gemm", &[&x, &w, &b], &z));
        x = z;
        if i + 1 < graph.layers.len() {
            let h = format!("h{i}");
            match graph.activation {
                Activation::Relu => nodes.push(node("Relu", &[&x], &h)),
                Activation::Swish => {
                    let s = format!("sigmoid{i}");
                    nodes.push(node("Sigmoid", &[&x], &s));
                    nodes.push(node("Mul", &[&x, &s], &h));
                }
            }
            x = h;
        }
    }
    init.push(tensor("max_action", &[graph.act_dim], &graph.max_action));
    nodes.push(node("Tanh", &[&x], "squashed"));
    nodes.push(node("Mul", &["squashed", "max_action"], "action"));
    let model = ModelProto {
        ir_version: IR_VERSION,
        producer_name: "cobimo".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: "a = max_action * tanh(f((obs - obs_mean) / obs_std)), the policy's \
                     deterministic action"
            .into(),
        graph: Some(GraphProto {
            node: nodes,
            name: "policy".into(),
            initializer: init,
            input: vec![rows_of("obs", graph.obs_dim)],
            output: vec![rows_of("action", graph.act_dim)],
        }),
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        metadata_props: metadata
            .iter()
            .map(|(k, v)| StringStringEntryProto {
                key: k.to_string(),
                value: v.to_string(),
            })
            .collect(),
    };
    model.encode_to_vec()
}

/// [`to_onnx`] written to `path` atomically (a temporary sibling, fsync, rename): a
/// failure leaves any previous file in place.
pub fn write_onnx(
    graph: &ActingGraph,
    metadata: &[(&str, &str)],
    path: &Path,
) -> Result<(), cobimo_store::StoreError> {
    let bytes = to_onnx(graph, metadata);
    cobimo_store::write_atomic(path, |f| std::io::Write::write_all(f, &bytes))
}
