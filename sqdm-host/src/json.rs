//! JSON as sqdm writes it: every `f32` as the shortest decimal that reads
//! back to the same `f32` (`0.001`, not `0.0010000000474974513`).
//!
//! `serde_json::to_value` widens an `f32` to `f64` and keeps the widening
//! noise; serialising to text first uses the `f32` formatter (ryu), and the
//! text read back is an `f64` whose own shortest decimal is that text.

use serde::Serialize;
use serde_json::Value;

/// `v` as a JSON value with every `f32` as its shortest decimal (`Null` if
/// it cannot be serialised, which the types sqdm writes never are).
pub fn value<T: Serialize + ?Sized>(v: &T) -> Value {
    serde_json::to_string(v)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(Value::Null)
}

/// `v` as pretty-printed JSON text (see [`value`]), with a final newline.
pub fn pretty<T: Serialize + ?Sized>(v: &T) -> String {
    let mut text = serde_json::to_string_pretty(&value(v)).unwrap_or_else(|_| "null".into());
    text.push('\n');
    text
}

#[cfg(test)]
mod tests {
    #[test]
    fn f32_is_printed_shortest() {
        let v = super::value(&serde_json::json!({ "a": 0.001f32 }));
        // json! itself widens; a struct field does not.
        #[derive(serde::Serialize)]
        struct S {
            a: f32,
        }
        assert_eq!(super::value(&S { a: 0.001 }).to_string(), r#"{"a":0.001}"#);
        assert_ne!(v.to_string(), r#"{"a":0.001}"#);
        assert_eq!(super::pretty(&S { a: 0.7 }), "{\n  \"a\": 0.7\n}\n");
    }
}
