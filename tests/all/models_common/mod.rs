//! Shared helpers of the models/nn integration tests: fixture paths and the fixture JSON
//! tensor format `{"shape": [...], "dtype": "f32"|"f64", "data": [...]}`.
#![allow(dead_code)]

use std::path::PathBuf;

use resflow::tensor::{Element, Tensor};
use serde_json::Value;

/// `tests/fixtures/models/<name>`.
pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/models")
        .join(name)
}

/// Parses a fixture JSON file.
pub fn read_json(name: &str) -> Value {
    let text = std::fs::read_to_string(fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// A fixture tensor as `Tensor<T>`.
pub fn tensor<T: Element>(v: &Value) -> Tensor<T> {
    let shape: Vec<usize> = v["shape"]
        .as_array()
        .expect("shape")
        .iter()
        .map(|s| s.as_u64().unwrap() as usize)
        .collect();
    let data: Vec<f64> = v["data"]
        .as_array()
        .expect("data")
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Tensor::from_f64s(&data, &shape)
}

/// max |a − b| / max(max |b|, floor).
pub fn max_rel_diff<T: Element>(a: &Tensor<T>, b: &Tensor<T>, floor: f64) -> f64 {
    assert_eq!(a.shape(), b.shape(), "shapes differ");
    let scale = b
        .data()
        .iter()
        .map(|v| v.as_f64().abs())
        .fold(floor, f64::max);
    max_abs_diff(a, b) / scale
}

/// max |a − b|.
pub fn max_abs_diff<T: Element>(a: &Tensor<T>, b: &Tensor<T>) -> f64 {
    assert_eq!(a.shape(), b.shape(), "shapes differ");
    a.data()
        .iter()
        .zip(b.data())
        .map(|(x, y)| (x.as_f64() - y.as_f64()).abs())
        .fold(0.0, f64::max)
}
