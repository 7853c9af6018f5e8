//! Code quantization for the wire: a pass's unit-length code as float32, float16 or int8.
//!
//! Components of a unit vector lie in [-1, 1], so int8 stores round(127 x). Whether a
//! format is safe is measured, not assumed: `nqr-tools eval` scores every format
//! (docs/results.md).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Quant {
    F32,
    F16,
    Int8,
}

impl Quant {
    pub const ALL: [Quant; 3] = [Quant::F32, Quant::F16, Quant::Int8];
    /// What growers send and seeders ask for by default (`format` in their configs):
    /// lossless for matching (docs/results.md, "Code formats").
    pub const DEFAULT: Quant = Quant::Int8;

    pub fn bytes_per_float(self) -> usize {
        match self {
            Quant::F32 => 4,
            Quant::F16 => 2,
            Quant::Int8 => 1,
        }
    }

    /// Little-endian bytes of a code.
    pub fn encode(self, code: &[f32]) -> Vec<u8> {
        match self {
            Quant::F32 => code.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Quant::F16 => code
                .iter()
                .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                .collect(),
            Quant::Int8 => code
                .iter()
                .map(|x| (x * 127.0).round().clamp(-127.0, 127.0) as i8 as u8)
                .collect(),
        }
    }

    /// A code back from its bytes; None when the length is not a whole number of floats.
    pub fn decode(self, bytes: &[u8]) -> Option<Vec<f32>> {
        let n = self.bytes_per_float();
        if !bytes.len().is_multiple_of(n) {
            return None;
        }
        Some(match self {
            Quant::F32 => bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Quant::F16 => bytes
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            Quant::Int8 => bytes.iter().map(|b| f32::from(*b as i8) / 127.0).collect(),
        })
    }

    /// What the receiver sees of a code sent in this format.
    pub fn round_trip(self, code: &[f32]) -> Vec<f32> {
        self.decode(&self.encode(code)).expect("whole floats")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_within_each_format_s_precision() {
        let code = [0.5f32, -0.25, 0.125, 0.8, -1.0, 0.0031];
        assert_eq!(Quant::F32.round_trip(&code), code.to_vec());
        for (q, tol) in [(Quant::F16, 1e-3), (Quant::Int8, 0.5 / 127.0 + 1e-6)] {
            for (a, b) in q.round_trip(&code).iter().zip(&code) {
                assert!((a - b).abs() <= tol, "{q:?}: {a} vs {b}");
            }
            assert_eq!(q.encode(&code).len(), code.len() * q.bytes_per_float());
        }
    }

    #[test]
    fn partial_floats_are_refused() {
        assert_eq!(Quant::F32.decode(&[0, 0, 0]), None);
        assert_eq!(Quant::F16.decode(&[0]), None);
    }
}
