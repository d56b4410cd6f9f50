//! The float [`Graph`] as an ONNX model (opset 17) for onnxruntime and TensorRT users.
//!
//! Interface: inputs `input{k}` in the deployed step's layout and real values before normalisation
//! (`input0` the event counts `[1, H, W, C]`, `input1` the vector `[1, n]`), then one `state{k}_in`
//! per recurrent state (`[1, C, H, W]`, zeros at the start of a sequence); outputs `output` (`[1, 4]`
//! for a student) and `state{k}_out`, to feed back as `state{k}_in` at the next step. Inside, the
//! input normalisations, then NCHW convolutions (`Conv` + `Relu`), `Gemm`, `GlobalAveragePool` +
//! `Flatten`, SiLU as `x · Sigmoid(x)`, `1 − x` as `Sub`, channel `Concat`. With
//! [`Precision::F16`] the convolution and `Gemm` weights and biases are stored as IEEE half floats
//! (half the file; what TensorRT's FP16 mode runs) and `Cast` to float inside the graph.

use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::{Dimension, dimension};
use onnx_protobuf::type_proto::{self, Value};
use onnx_protobuf::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto, TensorShapeProto, TypeProto,
    ValueInfoProto, attribute_proto::AttributeType,
};
use protobuf::{EnumOrUnknown, Message};
use thiserror::Error;

use crate::graph::{Graph, NodeId, Op};
use crate::quantize::Activation;

/// ONNX opset the model declares.
pub const OPSET: i64 = 17;

/// How the layer weights are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    /// 32-bit floats.
    #[default]
    F32,
    /// 16-bit floats, cast to 32-bit inside the graph.
    F16,
}

/// A graph that cannot be written as ONNX.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum OnnxError {
    /// An op on operands whose layouts ONNX cannot combine as the graph does.
    #[error("node {0}: {1}")]
    Layout(NodeId, String),
    /// Protobuf serialisation failed.
    #[error("serialising the model: {0}")]
    Serialise(String),
}

fn attr_int(name: &str, v: i64) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = Some(name.into());
    a.type_ = Some(EnumOrUnknown::new(AttributeType::INT));
    a.i = Some(v);
    a
}

fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = Some(name.into());
    a.type_ = Some(EnumOrUnknown::new(AttributeType::INTS));
    a.ints = v.to_vec();
    a
}

fn value_info(name: &str, dims: &[usize]) -> ValueInfoProto {
    let mut shape = TensorShapeProto::new();
    shape.dim = dims
        .iter()
        .map(|&d| {
            let mut dim = Dimension::new();
            dim.value = Some(dimension::Value::DimValue(d as i64));
            dim
        })
        .collect();
    let mut t = type_proto::Tensor::new();
    t.elem_type = Some(DataType::FLOAT as i32);
    t.shape = Some(shape).into();
    let mut ty = TypeProto::new();
    ty.value = Some(Value::TensorType(t));
    let mut v = ValueInfoProto::new();
    v.name = Some(name.into());
    v.type_ = Some(ty).into();
    v
}

struct Writer {
    g: GraphProto,
    fresh: usize,
    precision: Precision,
}

impl Writer {
    fn name(&mut self, stem: &str) -> String {
        self.fresh += 1;
        format!("{stem}_{}", self.fresh)
    }

    fn constant_f32(&mut self, stem: &str, dims: &[usize], data: Vec<f32>) -> String {
        let name = self.name(stem);
        let mut t = TensorProto::new();
        t.name = Some(name.clone());
        t.data_type = Some(DataType::FLOAT as i32);
        t.dims = dims.iter().map(|&d| d as i64).collect();
        t.float_data = data;
        self.g.initializer.push(t);
        name
    }

    /// A layer's weights or bias at the writer's precision, as a float value of the graph.
    fn parameter(&mut self, stem: &str, dims: &[usize], data: Vec<f32>) -> String {
        if self.precision == Precision::F32 {
            return self.constant_f32(stem, dims, data);
        }
        let name = self.name(stem);
        let mut t = TensorProto::new();
        t.name = Some(name.clone());
        t.data_type = Some(DataType::FLOAT16 as i32);
        t.dims = dims.iter().map(|&d| d as i64).collect();
        t.raw_data = Some(data.iter().flat_map(|&v| half::f16::from_f32(v).to_le_bytes()).collect());
        self.g.initializer.push(t);
        self.apply("Cast", &[&name], vec![attr_int("to", DataType::FLOAT as i64)])
    }

    fn constant_i64(&mut self, stem: &str, data: Vec<i64>) -> String {
        let name = self.name(stem);
        let mut t = TensorProto::new();
        t.name = Some(name.clone());
        t.data_type = Some(DataType::INT64 as i32);
        t.dims = vec![data.len() as i64];
        t.int64_data = data;
        self.g.initializer.push(t);
        name
    }

    fn node(&mut self, op: &str, inputs: &[&str], output: &str, attrs: Vec<AttributeProto>) {
        let mut n = NodeProto::new();
        n.op_type = Some(op.into());
        n.name = Some(self.name(op));
        n.input = inputs.iter().map(|s| s.to_string()).collect();
        n.output = vec![output.into()];
        n.attribute = attrs;
        self.g.node.push(n);
    }

    /// `op(inputs)` into a fresh value.
    fn apply(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        let out = self.name(op);
        self.node(op, inputs, &out, attrs);
        out
    }
}

/// Whether node `id` is a vector (`[1, n]` in ONNX) rather than an image (`[1, C, H, W]`).
fn is_vector(graph: &Graph, id: NodeId) -> bool {
    let n = &graph.nodes[id];
    match &n.op {
        Op::Fc { .. } | Op::GlobalAvgPool(_) => true,
        Op::Input { .. } => n.hwc[0] == 1 && n.hwc[1] == 1,
        Op::Conv { .. } | Op::State => false,
        Op::Add(a, _) | Op::Mul(a, _) | Op::Concat(a, _) | Op::Act(a, _) => is_vector(graph, *a),
    }
}

/// `[out][kh][kw][in]` (the core's layout) → `[out][in][kh][kw]` (ONNX's).
fn oihw(w: &[f32], [o, kh, kw, i]: [usize; 4]) -> Vec<f32> {
    let mut out = vec![0.0; w.len()];
    for oc in 0..o {
        for y in 0..kh {
            for x in 0..kw {
                for ic in 0..i {
                    out[((oc * i + ic) * kh + y) * kw + x] = w[((oc * kh + y) * kw + x) * i + ic];
                }
            }
        }
    }
    out
}

/// Writes `graph` as an ONNX model named `name` with weights at `precision` (see the module docs).
pub fn to_onnx(graph: &Graph, name: &str, precision: Precision) -> Result<Vec<u8>, OnnxError> {
    let mut w = Writer { g: GraphProto::new(), fresh: 0, precision };
    w.g.name = Some(name.into());
    let mut value: Vec<String> = Vec::with_capacity(graph.nodes.len());
    let mut states = Vec::new();
    for (id, node) in graph.nodes.iter().enumerate() {
        let [h, wd, c] = node.hwc;
        let image = [1, c, h, wd];
        let out = format!("n{id}");
        match &node.op {
            Op::Input { index, norm } => {
                let vector = is_vector(graph, id);
                let raw = format!("input{index}");
                w.g.input.push(value_info(&raw, &if vector { vec![1, c] } else { vec![1, h, wd, c] }));
                let mut x = raw;
                if !norm.is_empty() {
                    let n = norm.len();
                    // Per element along the input's flattened layout (HWC for images).
                    let dims = if vector {
                        vec![1, n]
                    } else if n == 1 {
                        vec![1]
                    } else {
                        vec![1, h, wd, c]
                    };
                    let offset = w.constant_f32("offset", &dims, norm.iter().map(|t| t.0).collect());
                    let gain = w.constant_f32("gain", &dims, norm.iter().map(|t| t.1).collect());
                    let hi = w.constant_f32("clip", &dims, norm.iter().map(|t| t.2).collect());
                    let lo = w.constant_f32("clip", &dims, norm.iter().map(|t| -t.2).collect());
                    let centred = w.apply("Sub", &[&x, &offset], vec![]);
                    let scaled = w.apply("Mul", &[&centred, &gain], vec![]);
                    let upper = w.apply("Min", &[&scaled, &hi], vec![]);
                    x = w.apply("Max", &[&upper, &lo], vec![]);
                }
                if vector {
                    w.node("Identity", &[&x], &out, vec![]);
                } else {
                    w.node("Transpose", &[&x], &out, vec![attr_ints("perm", &[0, 3, 1, 2])]);
                }
            }
            Op::State => {
                let k = states.len();
                let input = format!("state{k}_in");
                w.g.input.push(value_info(&input, &image));
                w.node("Identity", &[&input], &out, vec![]);
                states.push((id, k));
            }
            Op::Conv { x, w: weights, b, kernel, stride, pad, groups, relu } => {
                let ic = graph.nodes[*x].hwc[2] / groups;
                let wt =
                    w.parameter("weight", &[c, ic, kernel[0], kernel[1]], oihw(weights, [c, kernel[0], kernel[1], ic]));
                let bias = w.parameter("bias", &[c], b.clone());
                let attrs = vec![
                    attr_ints("kernel_shape", &[kernel[0] as i64, kernel[1] as i64]),
                    attr_ints("strides", &[stride[0] as i64, stride[1] as i64]),
                    attr_ints("pads", &[pad[0] as i64, pad[1] as i64, pad[0] as i64, pad[1] as i64]),
                    attr_int("group", *groups as i64),
                ];
                let target = if *relu { w.name("conv") } else { out.clone() };
                w.node("Conv", &[&value[*x], &wt, &bias], &target, attrs);
                if *relu {
                    w.node("Relu", &[&target], &out, vec![]);
                }
            }
            Op::Fc { x, w: weights, b, relu } => {
                let n_in = weights.len() / b.len();
                let input = if is_vector(graph, *x) {
                    value[*x].clone()
                } else {
                    w.apply("Flatten", &[&value[*x]], vec![attr_int("axis", 1)])
                };
                let wt = w.parameter("weight", &[b.len(), n_in], weights.clone());
                let bias = w.parameter("bias", &[b.len()], b.clone());
                let target = if *relu { w.name("gemm") } else { out.clone() };
                w.node("Gemm", &[&input, &wt, &bias], &target, vec![attr_int("transB", 1)]);
                if *relu {
                    w.node("Relu", &[&target], &out, vec![]);
                }
            }
            Op::Add(a, b) | Op::Concat(a, b) => {
                if is_vector(graph, *a) != is_vector(graph, *b) {
                    return Err(OnnxError::Layout(id, "an image and a vector".into()));
                }
                match node.op {
                    Op::Add(..) => w.node("Add", &[&value[*a], &value[*b]], &out, vec![]),
                    _ => w.node("Concat", &[&value[*a], &value[*b]], &out, vec![attr_int("axis", 1)]),
                }
            }
            Op::Mul(a, b) => {
                let per_channel = !is_vector(graph, *a) && is_vector(graph, *b);
                let factor = if per_channel {
                    let shape = w.constant_i64("shape", vec![1, c as i64, 1, 1]);
                    w.apply("Reshape", &[&value[*b], &shape], vec![])
                } else {
                    value[*b].clone()
                };
                w.node("Mul", &[&value[*a], &factor], &out, vec![]);
            }
            Op::GlobalAvgPool(x) => {
                let pooled = w.apply("GlobalAveragePool", &[&value[*x]], vec![]);
                w.node("Flatten", &[&pooled], &out, vec![attr_int("axis", 1)]);
            }
            Op::Act(x, f) => match f {
                Activation::Sigmoid => w.node("Sigmoid", &[&value[*x]], &out, vec![]),
                Activation::Tanh => w.node("Tanh", &[&value[*x]], &out, vec![]),
                Activation::Silu => {
                    let s = w.apply("Sigmoid", &[&value[*x]], vec![]);
                    w.node("Mul", &[&value[*x], &s], &out, vec![]);
                }
                Activation::OneMinus => {
                    let one = w.constant_f32("one", &[], vec![1.0]);
                    w.node("Sub", &[&one, &value[*x]], &out, vec![]);
                }
            },
        }
        value.push(out);
    }
    let out_dims = |id: NodeId| {
        let [h, wd, c] = graph.nodes[id].hwc;
        if is_vector(graph, id) { vec![1, c] } else { vec![1, c, h, wd] }
    };
    w.node("Identity", &[&value[graph.output]], "output", vec![]);
    w.g.output.push(value_info("output", &out_dims(graph.output)));
    for &(state, update) in &graph.state_updates {
        let k = states.iter().find(|(s, _)| *s == state).map_or(0, |(_, k)| *k);
        let name = format!("state{k}_out");
        w.node("Identity", &[&value[update]], &name, vec![]);
        w.g.output.push(value_info(&name, &out_dims(update)));
    }
    let mut model = ModelProto::new();
    model.ir_version = Some(8);
    model.producer_name = Some("evpilot-export".into());
    model.producer_version = Some(env!("CARGO_PKG_VERSION").into());
    let mut opset = OperatorSetIdProto::new();
    opset.domain = Some(String::new());
    opset.version = Some(OPSET);
    model.opset_import = vec![opset];
    model.graph = Some(w.g).into();
    model.write_to_bytes().map_err(|e| OnnxError::Serialise(e.to_string()))
}
