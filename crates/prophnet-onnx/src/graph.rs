//! Building an ONNX graph node by node: fresh value names, weights and constants as
//! initializers, and one method per standard operator the exporter uses (opset 17,
//! the default domain only).

use crate::proto::{
    attribute_type, data_type, AttributeProto, Dimension, DimensionValue, GraphProto, NodeProto,
    TensorProto, TensorShapeProto, TensorTypeProto, TypeProto, ValueInfoProto,
};

/// A graph under construction. Values are named by the strings the methods
/// return; nodes are appended in the order they are built, which is topological.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    next_id: usize,
}

/// One axis of a graph input or output.
#[derive(Debug, Clone, PartialEq)]
pub enum Axis {
    Fixed(usize),
    /// A dynamic axis with this name (the number of target agents).
    Named(&'static str),
}

fn attr_int(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_type::INT,
        i: value,
        ..Default::default()
    }
}

fn attr_ints(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_type::INTS,
        ints: values.to_vec(),
        ..Default::default()
    }
}

fn attr_float(name: &str, value: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_type::FLOAT,
        f: value,
        ..Default::default()
    }
}

fn value_info(name: &str, elem_type: i32, axes: &[Axis], doc: &str) -> ValueInfoProto {
    let dim = axes
        .iter()
        .map(|axis| Dimension {
            value: Some(match axis {
                Axis::Fixed(size) => DimensionValue::DimValue(*size as i64),
                Axis::Named(name) => DimensionValue::DimParam((*name).into()),
            }),
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type,
                shape: Some(TensorShapeProto { dim }),
            }),
        }),
        doc_string: doc.into(),
    }
}

impl GraphBuilder {
    /// A value name not used before, readable in a graph viewer.
    fn fresh(&mut self, hint: &str) -> String {
        self.next_id += 1;
        format!("{hint}_{}", self.next_id)
    }

    /// Declares a float graph input.
    pub fn input_f32(&mut self, name: &str, axes: &[Axis], doc: &str) -> String {
        self.inputs
            .push(value_info(name, data_type::FLOAT, axes, doc));
        name.into()
    }

    /// Declares an int64 graph input (indices).
    pub fn input_i64(&mut self, name: &str, axes: &[Axis], doc: &str) -> String {
        self.inputs
            .push(value_info(name, data_type::INT64, axes, doc));
        name.into()
    }

    /// Makes `value` the float graph output `name`.
    pub fn output_f32(&mut self, value: &str, name: &str, axes: &[Axis], doc: &str) {
        self.op("Identity", &[value], vec![], name, Some(name));
        self.outputs
            .push(value_info(name, data_type::FLOAT, axes, doc));
    }

    /// An f32 initializer named `name` (weights keep their checkpoint names).
    pub fn weight(&mut self, name: &str, dims: &[usize], values: &[f32]) -> String {
        assert_eq!(dims.iter().product::<usize>(), values.len(), "{name}");
        self.initializers.push(TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: data_type::FLOAT,
            name: name.into(),
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        });
        name.into()
    }

    /// An f32 constant of the given shape.
    pub fn const_f32(&mut self, hint: &str, dims: &[usize], values: &[f32]) -> String {
        let name = self.fresh(hint);
        self.weight(&name, dims, values)
    }

    /// A 1-D int64 constant (shapes, indices).
    pub fn const_i64(&mut self, hint: &str, values: &[i64]) -> String {
        let name = self.fresh(hint);
        self.initializers.push(TensorProto {
            dims: vec![values.len() as i64],
            data_type: data_type::INT64,
            name: name.clone(),
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        });
        name
    }

    /// Appends a node with one output and returns the output's name (`output`, or a
    /// fresh name after `hint`).
    fn op(
        &mut self,
        op_type: &str,
        inputs: &[&str],
        attribute: Vec<AttributeProto>,
        hint: &str,
        output: Option<&str>,
    ) -> String {
        let output = output.map_or_else(|| self.fresh(hint), str::to_owned);
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| (*s).to_owned()).collect(),
            output: vec![output.clone()],
            name: format!("{op_type}_{}", self.nodes.len()),
            op_type: op_type.into(),
            attribute,
            domain: String::new(),
        });
        output
    }

    pub fn add(&mut self, a: &str, b: &str) -> String {
        self.op("Add", &[a, b], vec![], "add", None)
    }

    pub fn mul(&mut self, a: &str, b: &str) -> String {
        self.op("Mul", &[a, b], vec![], "mul", None)
    }

    /// `x` times a scalar constant.
    pub fn scale(&mut self, x: &str, factor: f32) -> String {
        let factor = self.const_f32("factor", &[], &[factor]);
        self.mul(x, &factor)
    }

    pub fn matmul(&mut self, a: &str, b: &str) -> String {
        self.op("MatMul", &[a, b], vec![], "matmul", None)
    }

    pub fn tanh(&mut self, x: &str) -> String {
        self.op("Tanh", &[x], vec![], "tanh", None)
    }

    /// Reshape to `shape` (ONNX rules: 0 keeps the input's size, −1 is inferred).
    pub fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let shape = self.const_i64("shape", shape);
        self.op("Reshape", &[x, &shape], vec![], "reshape", None)
    }

    pub fn transpose(&mut self, x: &str, perm: &[i64]) -> String {
        self.op(
            "Transpose",
            &[x],
            vec![attr_ints("perm", perm)],
            "transpose",
            None,
        )
    }

    /// `x[start..end]` along each of `axes`.
    pub fn slice(&mut self, x: &str, axes: &[i64], starts: &[i64], ends: &[i64]) -> String {
        let starts = self.const_i64("starts", starts);
        let ends = self.const_i64("ends", ends);
        let axes = self.const_i64("axes", axes);
        self.op("Slice", &[x, &starts, &ends, &axes], vec![], "slice", None)
    }

    /// Rows `indices` of `data` along `axis`.
    pub fn gather(&mut self, data: &str, indices: &str, axis: i64) -> String {
        self.op(
            "Gather",
            &[data, indices],
            vec![attr_int("axis", axis)],
            "gather",
            None,
        )
    }

    pub fn concat(&mut self, parts: &[&str], axis: i64) -> String {
        self.op(
            "Concat",
            parts,
            vec![attr_int("axis", axis)],
            "concat",
            None,
        )
    }

    pub fn unsqueeze(&mut self, x: &str, axes: &[i64]) -> String {
        let axes = self.const_i64("axes", axes);
        self.op("Unsqueeze", &[x, &axes], vec![], "unsqueeze", None)
    }

    pub fn squeeze(&mut self, x: &str, axes: &[i64]) -> String {
        let axes = self.const_i64("axes", axes);
        self.op("Squeeze", &[x, &axes], vec![], "squeeze", None)
    }

    pub fn softmax(&mut self, x: &str, axis: i64) -> String {
        self.op(
            "Softmax",
            &[x],
            vec![attr_int("axis", axis)],
            "softmax",
            None,
        )
    }

    /// LayerNormalization over the last axis (opset 17).
    pub fn layer_norm(&mut self, x: &str, weight: &str, bias: &str, epsilon: f32) -> String {
        self.op(
            "LayerNormalization",
            &[x, weight, bias],
            vec![attr_int("axis", -1), attr_float("epsilon", epsilon)],
            "layer_norm",
            None,
        )
    }

    /// Boolean `x ≥ threshold`.
    pub fn at_least(&mut self, x: &str, threshold: f32) -> String {
        let threshold = self.const_f32("threshold", &[], &[threshold]);
        self.op("GreaterOrEqual", &[x, &threshold], vec![], "at_least", None)
    }

    /// `condition ? a : b`, elementwise with broadcasting.
    pub fn where_(&mut self, condition: &str, a: &str, b: &str) -> String {
        self.op("Where", &[condition, a, b], vec![], "where", None)
    }

    /// The maximum over `axes`, those axes removed.
    pub fn reduce_max(&mut self, x: &str, axes: &[i64]) -> String {
        self.op(
            "ReduceMax",
            &[x],
            vec![attr_ints("axes", axes), attr_int("keepdims", 0)],
            "reduce_max",
            None,
        )
    }

    /// The shape of `x` (a 1-D int64 tensor).
    pub fn shape(&mut self, x: &str) -> String {
        self.op("Shape", &[x], vec![], "shape", None)
    }

    /// `x` broadcast to the runtime shape `shape`.
    pub fn expand(&mut self, x: &str, shape: &str) -> String {
        self.op("Expand", &[x, shape], vec![], "expand", None)
    }

    /// The finished graph.
    pub fn finish(self, name: &str, doc: &str) -> GraphProto {
        GraphProto {
            node: self.nodes,
            name: name.into(),
            initializer: self.initializers,
            doc_string: doc.into(),
            input: self.inputs,
            output: self.outputs,
        }
    }
}
