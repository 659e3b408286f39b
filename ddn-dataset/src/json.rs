//! JSON helpers for the official layout: objects whose key order matters and whose
//! duplicate keys must be caught (serde's maps keep the last value silently), and error
//! positions for messages.

use std::fmt;
use std::marker::PhantomData;
use std::path::Path;

use serde::de::{self, Deserialize, Deserializer, MapAccess, Visitor};

use crate::error::{DatasetError, Result};

/// A JSON object read in file order; a repeated key is a parse error at its position.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct OrderedMap<K, V>(pub Vec<(K, V)>);

impl<'de, K, V> Deserialize<'de> for OrderedMap<K, V>
where
    K: Deserialize<'de> + PartialEq + fmt::Debug,
    V: Deserialize<'de>,
{
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V_<K, V>(PhantomData<(K, V)>);
        impl<'de, K, V> Visitor<'de> for V_<K, V>
        where
            K: Deserialize<'de> + PartialEq + fmt::Debug,
            V: Deserialize<'de>,
        {
            type Value = OrderedMap<K, V>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Self::Value, A::Error> {
                let mut out: Vec<(K, V)> = Vec::new();
                // Keys are few thousand at most; a linear duplicate scan would be quadratic,
                // so remember their debug form in a hash set.
                let mut seen = std::collections::HashSet::new();
                while let Some(key) = map.next_key::<K>()? {
                    let shown = format!("{key:?}");
                    let value = map.next_value::<V>()?;
                    if !seen.insert(shown.clone()) {
                        return Err(de::Error::custom(format!(
                            "key {shown} appears twice in the same object"
                        )));
                    }
                    out.push((key, value));
                }
                Ok(OrderedMap(out))
            }
        }
        d.deserialize_map(V_(PhantomData))
    }
}

/// Parses `text` (the contents of `path`) as `T`, mapping errors to [`DatasetError::Json`].
pub(crate) fn parse<'a, T: Deserialize<'a>>(path: &Path, text: &'a str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| json_error(path, &e))
}

pub(crate) fn json_error(path: &Path, e: &serde_json::Error) -> DatasetError {
    // serde_json appends " at line L column C" to its message; the fields carry it already.
    let msg = e.to_string();
    let message = match msg.rfind(" at line ") {
        Some(i) if e.line() > 0 => msg[..i].to_owned(),
        _ => msg,
    };
    DatasetError::Json {
        path: path.to_owned(),
        line: e.line(),
        column: e.column(),
        message,
    }
}

/// Reads a file to a string, naming it on failure.
pub(crate) fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        path: path.to_owned(),
        source,
    })
}

/// The 1-based line of the first occurrence of `needle` as a JSON string (quoted and
/// escaped as serde_json writes it); 0 when it is not found.
pub(crate) fn line_of_json_string(text: &str, needle: &str) -> usize {
    find_json_string(text, 0, needle).map_or(0, |i| line_col(text, i).0)
}

/// Byte offset of the first occurrence of `needle`, quoted and escaped as serde_json
/// writes it, at or after byte `from`.
pub(crate) fn find_json_string(text: &str, from: usize, needle: &str) -> Option<usize> {
    let quoted = serde_json::to_string(needle).ok()?;
    text.get(from..)?.find(&quoted).map(|i| i + from)
}

/// 1-based (line, column) of byte `offset`; the column counts characters.
pub(crate) fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.bytes().filter(|&b| b == b'\n').count() + 1;
    let start = before.rfind('\n').map_or(0, |i| i + 1);
    (line, before[start..].chars().count() + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ordered_map_keeps_order_and_rejects_duplicates() {
        let m: OrderedMap<String, Vec<u8>> =
            serde_json::from_str(r#"{"b": [1], "a": [2, 3]}"#).unwrap();
        assert_eq!(m.0[0].0, "b");
        assert_eq!(m.0[1].1, vec![2, 3]);
        let e = serde_json::from_str::<OrderedMap<String, Vec<u8>>>("{\"a\": [],\n \"a\": [1]}")
            .unwrap_err();
        assert!(e.to_string().contains("appears twice"), "{e}");
        assert_eq!(e.line(), 2);
    }

    #[test]
    fn errors_carry_line_and_column() {
        let p = Path::new("x.json");
        let e = parse::<OrderedMap<String, Vec<String>>>(p, "{\n  \"a\": [\"x\",]\n}").unwrap_err();
        match e {
            DatasetError::Json { line, column, .. } => {
                assert_eq!(line, 2);
                assert!(column > 0);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn finds_lines() {
        let t = "{\n \"a\": 1,\n \"b\\\"q\": 2\n}";
        assert_eq!(line_of_json_string(t, "a"), 2);
        assert_eq!(line_col(t, find_json_string(t, 0, "a").unwrap()), (2, 2));
        assert_eq!(line_of_json_string(t, "b\"q"), 3);
        assert_eq!(line_of_json_string(t, "zz"), 0);
    }
}
