//! A policy's actor as an ONNX model (`learner export`): the network that
//! chooses actions — input → Linear, tanh → Linear, tanh → LSTM → logits, or
//! the LSTM first (`policy.lstm_first`) — with its recurrent state explicit,
//! so a runtime that knows nothing of dialnav steps it one turn at a time:
//!
//! - inputs `obs [batch, input_dim]`, `h [batch, hidden]`, `c [batch, hidden]`
//!   (zeros at an episode's first turn);
//! - outputs `logits [batch, actions]`, `h_out`, `c_out` (the next turn's
//!   `h` and `c`).
//!
//! Built from the checkpoint's weights ([`FlatWeights`]) into the messages
//! of `onnx/model.proto`; f32 throughout, the batch dimension symbolic. The
//! LSTM is ONNX's `LSTM` operator, whose gates are ordered input, output,
//! forget, cell where PyTorch's are input, forget, cell, output: the
//! exporter reorders the gate blocks of the weights and biases.

use dialnav_common::agent::policy::{FlatWeights, PolicyConfig};
use dialnav_common::agent::sequence::Cell;
use prost::Message;

/// The generated messages of `onnx/model.proto` (package `onnx`).
#[allow(missing_docs, clippy::all, unused_qualifications)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

use pb::attribute_proto::AttributeType;
use pb::tensor_proto::DataType;

/// The graph's input and output names, in their order.
pub const INPUTS: [&str; 3] = ["obs", "h", "c"];
/// The graph's outputs, in their order.
pub const OUTPUTS: [&str; 3] = ["logits", "h_out", "c_out"];
/// The symbolic batch dimension of every input and output.
pub const BATCH: &str = "batch";

/// An ONNX operator-set version the exporter writes: 14 (the first whose
/// `LSTM` has the `layout` attribute and whose `Squeeze`/`Unsqueeze` take
/// their axes as an input) to 21.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Opset(i64);

impl Opset {
    /// The default: 17.
    pub const DEFAULT: Opset = Opset(17);
    /// The versions covered.
    pub const RANGE: std::ops::RangeInclusive<i64> = 14..=21;

    /// `version` when covered.
    pub fn new(version: i64) -> Result<Opset, OnnxError> {
        if Opset::RANGE.contains(&version) {
            Ok(Opset(version))
        } else {
            Err(OnnxError::Opset(version))
        }
    }

    /// The version number.
    pub fn version(self) -> i64 {
        self.0
    }

    /// The IR version of the file: the oldest that allows this opset
    /// (ONNX's version table: IR 8 up to opset 18, 9 for 19–20, 10 for 21).
    pub fn ir_version(self) -> i64 {
        match self.0 {
            ..=18 => 8,
            19..=20 => 9,
            _ => 10,
        }
    }
}

impl Default for Opset {
    fn default() -> Self {
        Opset::DEFAULT
    }
}

/// Why a network could not be exported.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OnnxError {
    /// A config the exporter does not cover.
    #[error("field `{field}`: {message}")]
    Unsupported {
        /// The config field.
        field: &'static str,
        /// What is not covered.
        message: String,
    },
    /// An opset outside [`Opset::RANGE`].
    #[error("opset {0} is not covered: the exporter writes opsets 14 to 21")]
    Opset(i64),
    /// A weight the actor needs is missing or of another shape.
    #[error("weight `{name}`: {message}")]
    Weight {
        /// The weight.
        name: String,
        /// What is wrong with it.
        message: String,
    },
}

/// What the model says about itself: its producer version and the
/// `metadata_props` a runtime shows (method, checkpoint, revision).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ModelInfo {
    /// The producing build (`dialnav 0.1.0 (revision …)`).
    pub producer_version: String,
    /// The model's doc string.
    pub doc: String,
    /// Key-value metadata.
    pub metadata: Vec<(String, String)>,
}

/// The actor of a model of `config` with `weights`, for inputs of
/// `input_dim` floats and `num_actions` logits, as an ONNX model.
pub fn actor_model(
    weights: &FlatWeights,
    config: &PolicyConfig,
    input_dim: usize,
    num_actions: usize,
    opset: Opset,
    info: &ModelInfo,
) -> Result<pb::ModelProto, OnnxError> {
    if config.cell != Cell::Lstm {
        return Err(OnnxError::Unsupported {
            field: "policy.cell",
            message: format!(
                "{:?}: the exporter covers the paper's LSTM only",
                config.cell.name()
            ),
        });
    }
    let (d, m, h, a) = (
        input_dim as i64,
        config.mlp_hidden,
        config.hidden,
        num_actions as i64,
    );
    let (l1_in, cell_in, head_in) = if config.lstm_first {
        (h, d, m)
    } else {
        (d, m, h)
    };
    let w = Weights(weights);
    let mut g = Graph::default();
    g.linear(
        "l1",
        w.get("actor.l1.weight", &[m, l1_in])?,
        w.get("actor.l1.bias", &[m])?,
    );
    g.linear(
        "l2",
        w.get("actor.l2.weight", &[m, m])?,
        w.get("actor.l2.bias", &[m])?,
    );
    g.linear(
        "pi",
        w.get("pi.weight", &[a, head_in])?,
        w.get("pi.bias", &[a])?,
    );
    let rows = 4 * h;
    let w_ih = w.get("actor.lstm.weight_ih_l0", &[rows, cell_in])?;
    let w_hh = w.get("actor.lstm.weight_hh_l0", &[rows, h])?;
    let b_ih = w.get("actor.lstm.bias_ih_l0", &[rows])?;
    let b_hh = w.get("actor.lstm.bias_hh_l0", &[rows])?;
    g.init("lstm.W", &[1, rows, cell_in], onnx_gates(w_ih, h as usize));
    g.init("lstm.R", &[1, rows, h], onnx_gates(w_hh, h as usize));
    let mut bias = onnx_gates(b_ih, h as usize);
    bias.extend(onnx_gates(b_hh, h as usize));
    g.init("lstm.B", &[1, 2 * rows], bias);
    g.init_i64("axes.0", &[0]);
    g.init_i64("axes.01", &[0, 1]);

    let mlp = |g: &mut Graph, x: &str| -> String {
        let a1 = g.gemm("l1", x);
        let t1 = g.unary("Tanh", &a1);
        let a2 = g.gemm("l2", &t1);
        g.unary("Tanh", &a2)
    };
    let lstm_in = if config.lstm_first {
        "obs".to_owned()
    } else {
        mlp(&mut g, "obs")
    };
    let seq = g.op("Unsqueeze", &[&lstm_in, "axes.0"], &[], 1).remove(0);
    let h0 = g.op("Unsqueeze", &["h", "axes.0"], &[], 1).remove(0);
    let c0 = g.op("Unsqueeze", &["c", "axes.0"], &[], 1).remove(0);
    let out = g.op(
        "LSTM",
        &[&seq, "lstm.W", "lstm.R", "lstm.B", "", &h0, &c0],
        &[int_attr("hidden_size", h)],
        3,
    );
    let features = g.op("Squeeze", &[&out[0], "axes.01"], &[], 1).remove(0);
    let head_input = if config.lstm_first {
        mlp(&mut g, &features)
    } else {
        features
    };
    g.node(
        "Gemm",
        &[&head_input, "pi.weight", "pi.bias"],
        &["logits"],
        &[int_attr("transB", 1)],
    );
    g.node("Squeeze", &[&out[1], "axes.0"], &["h_out"], &[]);
    g.node("Squeeze", &[&out[2], "axes.0"], &["c_out"], &[]);

    let graph = pb::GraphProto {
        node: g.nodes,
        name: "dialnav_actor".into(),
        initializer: g.initializers,
        doc_string: "One turn of the actor: the input encoded as ENV_SPEC §6 says and the \
                     LSTM's state before the turn (zeros at an episode's start) give the \
                     action logits and the state after it."
            .into(),
        input: vec![
            value_info(
                "obs",
                d,
                "the policy input (the sidecar JSON lists every index)",
            ),
            value_info(
                "h",
                h,
                "the LSTM's hidden state before this turn (zeros at an episode's start)",
            ),
            value_info(
                "c",
                h,
                "the LSTM's cell state before this turn (zeros at an episode's start)",
            ),
        ],
        output: vec![
            value_info(
                "logits",
                a,
                "one logit per action (the sidecar's action table); the evaluation takes the arg-max",
            ),
            value_info("h_out", h, "the hidden state for the next turn"),
            value_info("c_out", h, "the cell state for the next turn"),
        ],
    };
    Ok(pb::ModelProto {
        ir_version: opset.ir_version(),
        producer_name: "dialnav".into(),
        producer_version: info.producer_version.clone(),
        doc_string: info.doc.clone(),
        graph: Some(graph),
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: opset.version(),
        }],
        metadata_props: info
            .metadata
            .iter()
            .map(|(k, v)| pb::StringStringEntryProto {
                key: k.clone(),
                value: v.clone(),
            })
            .collect(),
    })
}

/// The model's bytes: what a `.onnx` file holds.
pub fn to_bytes(model: &pb::ModelProto) -> Vec<u8> {
    model.encode_to_vec()
}

/// Lookup of the checkpoint's weights by name, shape checked.
struct Weights<'a>(&'a FlatWeights);

impl Weights<'_> {
    fn get(&self, name: &str, shape: &[i64]) -> Result<&[f32], OnnxError> {
        let Some((_, s, values)) = self.0.tensors.iter().find(|(n, _, _)| n == name) else {
            return Err(OnnxError::Weight {
                name: name.into(),
                message: "missing from the checkpoint".into(),
            });
        };
        if s.as_slice() != shape || values.len() as i64 != shape.iter().product::<i64>() {
            return Err(OnnxError::Weight {
                name: name.into(),
                message: format!("shape {s:?}, the config's network has {shape:?}"),
            });
        }
        Ok(values)
    }
}

/// PyTorch's gate blocks (input, forget, cell, output; `h` rows each, the
/// rows of `values` contiguous) in ONNX's order: input, output, forget, cell.
fn onnx_gates(values: &[f32], h: usize) -> Vec<f32> {
    let block = values.len() / 4;
    debug_assert_eq!(block % h, 0);
    [0, 3, 1, 2]
        .iter()
        .flat_map(|&g| values[g * block..(g + 1) * block].iter().copied())
        .collect()
}

/// Nodes and initializers as they are added, with fresh value names.
#[derive(Default)]
struct Graph {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    next: usize,
}

impl Graph {
    fn init(&mut self, name: &str, dims: &[i64], values: Vec<f32>) {
        self.initializers.push(pb::TensorProto {
            dims: dims.to_vec(),
            data_type: DataType::Float as i32,
            name: name.into(),
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        });
    }

    fn init_i64(&mut self, name: &str, values: &[i64]) {
        self.initializers.push(pb::TensorProto {
            dims: vec![values.len() as i64],
            data_type: DataType::Int64 as i32,
            name: name.into(),
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        });
    }

    /// A linear layer's weight `[out, in]` and bias, named `NAME.weight`
    /// and `NAME.bias` as in the checkpoint.
    fn linear(&mut self, name: &str, weight: &[f32], bias: &[f32]) {
        let out = bias.len() as i64;
        self.init(
            &format!("{name}.weight"),
            &[out, weight.len() as i64 / out],
            weight.to_vec(),
        );
        self.init(&format!("{name}.bias"), &[out], bias.to_vec());
    }

    fn node(&mut self, op: &str, inputs: &[&str], outputs: &[&str], attrs: &[pb::AttributeProto]) {
        let name = format!("{op}_{}", self.nodes.len());
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| (*s).to_owned()).collect(),
            output: outputs.iter().map(|s| (*s).to_owned()).collect(),
            name,
            op_type: op.into(),
            attribute: attrs.to_vec(),
            doc_string: String::new(),
            domain: String::new(),
        });
    }

    /// A node with `n` fresh outputs; their names.
    fn op(
        &mut self,
        op: &str,
        inputs: &[&str],
        attrs: &[pb::AttributeProto],
        n: usize,
    ) -> Vec<String> {
        let outputs: Vec<String> = (0..n)
            .map(|_| {
                self.next += 1;
                format!("v{}", self.next)
            })
            .collect();
        let refs: Vec<&str> = outputs.iter().map(String::as_str).collect();
        self.node(op, inputs, &refs, attrs);
        outputs
    }

    fn unary(&mut self, op: &str, x: &str) -> String {
        self.op(op, &[x], &[], 1).remove(0)
    }

    /// `x · NAMEᵀ + bias`, ONNX's Gemm with `transB`.
    fn gemm(&mut self, layer: &str, x: &str) -> String {
        self.op(
            "Gemm",
            &[x, &format!("{layer}.weight"), &format!("{layer}.bias")],
            &[int_attr("transB", 1)],
            1,
        )
        .remove(0)
    }
}

fn int_attr(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        i,
        r#type: AttributeType::Int as i32,
        ..Default::default()
    }
}

/// A float tensor `[batch, width]` with its documentation.
fn value_info(name: &str, width: i64, doc: &str) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: vec![
                        Dimension {
                            value: Some(Value::DimParam(BATCH.into())),
                        },
                        Dimension {
                            value: Some(Value::DimValue(width)),
                        },
                    ],
                }),
            })),
        }),
        doc_string: doc.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dialnav_common::agent::policy::ActorCritic;
    use tch::Device;

    fn weights(config: &PolicyConfig) -> FlatWeights {
        ActorCritic::new_seeded(config, 79, 32, Device::Cpu, 3).to_flat()
    }

    fn dims(v: &pb::ValueInfoProto) -> Vec<String> {
        use pb::tensor_shape_proto::dimension::Value;
        let Some(pb::type_proto::Value::TensorType(t)) = v.r#type.as_ref().unwrap().value.as_ref()
        else {
            panic!("a tensor")
        };
        t.shape
            .as_ref()
            .unwrap()
            .dim
            .iter()
            .map(|d| match d.value.as_ref().unwrap() {
                Value::DimParam(p) => p.clone(),
                Value::DimValue(v) => v.to_string(),
            })
            .collect()
    }

    #[test]
    fn the_graph_has_the_explicit_state_inputs_and_outputs_and_decodes_back() {
        for lstm_first in [false, true] {
            let config = PolicyConfig {
                lstm_first,
                ..PolicyConfig::default()
            };
            let model = actor_model(
                &weights(&config),
                &config,
                79,
                32,
                Opset::DEFAULT,
                &ModelInfo::default(),
            )
            .unwrap();
            let back = pb::ModelProto::decode(to_bytes(&model).as_slice()).unwrap();
            assert_eq!(back, model);
            assert_eq!((back.ir_version, back.opset_import[0].version), (8, 17));
            let g = back.graph.unwrap();
            let names =
                |v: &[pb::ValueInfoProto]| v.iter().map(|v| v.name.clone()).collect::<Vec<_>>();
            assert_eq!(names(&g.input), INPUTS);
            assert_eq!(names(&g.output), OUTPUTS);
            assert_eq!(dims(&g.input[0]), ["batch", "79"]);
            assert_eq!(dims(&g.input[1]), ["batch", "256"]);
            assert_eq!(dims(&g.output[0]), ["batch", "32"]);
            let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
            let lstm = ops.iter().position(|o| *o == "LSTM").unwrap();
            let gemms_before = ops[..lstm].iter().filter(|o| **o == "Gemm").count();
            assert_eq!(gemms_before, if lstm_first { 0 } else { 2 }, "{ops:?}");
            let w = g.initializer.iter().find(|t| t.name == "lstm.W").unwrap();
            assert_eq!(w.dims, [1, 1024, if lstm_first { 79 } else { 64 }]);
            assert_eq!(w.raw_data.len(), 4 * 1024 * w.dims[2] as usize);
        }
    }

    #[test]
    fn gate_blocks_move_to_onnx_order() {
        // Four gates of two rows of one value: i i f f g g o o.
        let torch = [0., 0., 1., 1., 2., 2., 3., 3.];
        assert_eq!(onnx_gates(&torch, 2), [0., 0., 3., 3., 1., 1., 2., 2.]);
    }

    #[test]
    fn other_cells_wrong_weights_and_opsets_are_refused_by_name() {
        let config = PolicyConfig {
            cell: Cell::Gru,
            ..PolicyConfig::default()
        };
        let e = actor_model(
            &weights(&config),
            &config,
            79,
            32,
            Opset::DEFAULT,
            &ModelInfo::default(),
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("field `policy.cell`"), "{e}");
        let config = PolicyConfig::default();
        let e = actor_model(
            &weights(&config),
            &config,
            80,
            32,
            Opset::DEFAULT,
            &ModelInfo::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("actor.l1.weight"), "{e}");
        assert!(Opset::new(13).unwrap_err().to_string().contains("opset 13"));
        assert_eq!(Opset::new(21).unwrap().ir_version(), 10);
    }
}
