//! Helpers shared by the environments: Python-exact rounding, trace JSON, render symbols.

use serde_json::Value;

/// Python's `round(v, 2)` on a double: the exact binary value of `v` times 100 rounded to the
/// nearest integer, ties to even, then divided by 100 (correctly rounded, as Python's `strtod`).
///
/// Exact for |v| < 2⁴⁶ (≈ 7·10¹³), far beyond anything the environments round; larger or
/// non-finite values are returned unchanged.
pub fn round2(v: f64) -> f64 {
    if !v.is_finite() || v.abs() >= (1u64 << 46) as f64 {
        return v;
    }
    let bits = v.to_bits();
    let negative = bits >> 63 == 1;
    let biased = ((bits >> 52) & 0x7ff) as i32;
    let fraction = bits & ((1u64 << 52) - 1);
    // v = ±m · 2^e exactly.
    let (m, e) = if biased == 0 {
        (fraction, -1074)
    } else {
        (fraction | (1u64 << 52), biased - 1075)
    };
    let p = m as u128 * 100;
    let n: u128 = if e >= 0 {
        p << e // unreachable for |v| < 2^46 with a 53-bit mantissa, kept for completeness
    } else {
        let k = (-e) as u32;
        if k >= 127 {
            0 // p < 2^60, so p / 2^k < 2^-67: rounds to 0
        } else {
            let q = p >> k;
            let r = p - (q << k);
            let half = 1u128 << (k - 1);
            if r > half || (r == half && q & 1 == 1) {
                q + 1
            } else {
                q
            }
        }
    };
    // n ≤ 2^46 · 100 < 2^53: exact as f64, so the division is the correctly rounded n / 100.
    let r = n as f64 / 100.0;
    if negative { -r } else { r }
}

/// An f32 as a JSON number written with its shortest round-tripping decimal (0.17, not
/// 0.17000000178813934); non-finite values become `null`.
pub(crate) fn f32_json(v: f32) -> Value {
    // The shortest decimal of an f32 parses back to the f64 nearest it, which casts back to `v`.
    v.to_string()
        .parse::<f64>()
        .ok()
        .and_then(serde_json::Number::from_f64)
        .map_or(Value::Null, Value::Number)
}

/// `[[…], …]`: the agent-major observation matrix `[n, d]` as nested JSON arrays.
pub(crate) fn obs_json(obs: &[f32], obs_dim: usize) -> Value {
    Value::Array(
        obs.chunks(obs_dim)
            .map(|row| Value::Array(row.iter().map(|&v| f32_json(v)).collect()))
            .collect(),
    )
}

/// `[f32]` as a JSON array.
pub(crate) fn f32s_json(values: &[f32]) -> Value {
    Value::Array(values.iter().map(|&v| f32_json(v)).collect())
}

/// `[x, y]` as a JSON array.
pub(crate) fn cell_json(x: usize, y: usize) -> Value {
    Value::Array(vec![Value::from(x), Value::from(y)])
}

/// The render symbol of agent `i`: `0`–`9`, then `a`–`z`, then `A`–`Z`, then `?`.
pub(crate) fn agent_symbol(i: usize) -> char {
    const SYMBOLS: &[u8] = b"0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ";
    SYMBOLS.get(i).map_or('?', |&b| b as char)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round2_matches_python() {
        // Values and results printed by CPython 3: repr(round(v, 2)).
        let cases: [(f64, f64); 18] = [
            (2.675, 2.67),
            (0.125, 0.12),
            (0.375, 0.38),
            (1.005, 1.0),
            (0.285, 0.28),
            (-0.125, -0.12),
            (1.0 / 6.0, 0.17),
            (5.0 / 6.0, 0.83),
            (2.0 / 3.0, 0.67),
            (0.015, 0.01),
            (0.005, 0.01),
            (0.045, 0.04),
            (5.0 * 249.0 / 250.0, 4.98),
            (1.0 / 15.0, 0.07),
            (1e-320, 0.0),
            (12345.675, 12345.67),
            (0.0, 0.0),
            (1.0, 1.0),
        ];
        for (v, want) in cases {
            assert_eq!(round2(v).to_bits(), want.to_bits(), "round2({v:?})");
        }
        assert!(round2(-1e-320).is_sign_negative());
        assert!(round2(f64::NAN).is_nan());
    }

    #[test]
    fn json_floats_are_short() {
        assert_eq!(f32_json(0.17).to_string(), "0.17");
        assert_eq!(f32_json(9.98).to_string(), "9.98");
        assert_eq!(f32_json(1.0).to_string(), "1.0");
        assert_eq!(f32_json(f32::NAN), Value::Null);
        let back = f32_json(0.1f32 + 0.2f32).as_f64().expect("number") as f32;
        assert_eq!(back, 0.1f32 + 0.2f32);
        assert_eq!(agent_symbol(0), '0');
        assert_eq!(agent_symbol(10), 'a');
        assert_eq!(agent_symbol(36), 'A');
        assert_eq!(agent_symbol(62), '?');
    }
}
