//! Mutations of JSON documents (nuScenes tables, the PnP manifest and results, checkpoint
//! configs, the safetensors header) at the value level: numbers to extremes, strings swapped
//! for other strings of the document (so links point at the wrong row, at themselves, or at
//! nothing), keys removed or renamed, array rows removed or repeated, types changed.

use serde_json::{Map, Number, Value, json};

use crate::choices::Choices;

/// JSON pointers of every node under `value` (the root is `""`).
fn pointers(value: &Value, at: String, out: &mut Vec<String>) {
    match value {
        Value::Object(map) => {
            for (k, v) in map {
                let key = k.replace('~', "~0").replace('/', "~1");
                pointers(v, format!("{at}/{key}"), out);
            }
        }
        Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                pointers(v, format!("{at}/{i}"), out);
            }
        }
        _ => {}
    }
    out.push(at);
}

fn strings(value: &Value, out: &mut Vec<String>) {
    match value {
        Value::String(s) => out.push(s.clone()),
        Value::Object(map) => map.values().for_each(|v| strings(v, out)),
        Value::Array(items) => items.iter().for_each(|v| strings(v, out)),
        _ => {}
    }
}

/// A number likely to break a count, size, offset or index.
fn number(c: &mut Choices, original: Option<&Number>) -> Value {
    let base = original.and_then(Number::as_f64).unwrap_or(1.0);
    match c.below(14) {
        0 => json!(0),
        1 => json!(-1),
        2 => json!(1),
        3 => json!(1e308),
        4 => json!(-1e308),
        5 => json!(1.5),
        6 => json!(u64::MAX),
        7 => json!(i64::MIN),
        8 => json!((1u64 << 53) + 1),
        9 => json!(1u64 << 32),
        10 => json!(1e-300),
        11 => json!(base * 1000.0),
        12 => json!(u32::MAX),
        _ => original.and_then(Number::as_u64).map_or(json!(base + 1.0), |n| json!(n + 1)),
    }
}

fn replacement(c: &mut Choices, node: &Value, strings_of_doc: &[String]) -> Value {
    match node {
        Value::Number(n) if c.chance(3, 4) => number(c, Some(n)),
        Value::String(s) if c.chance(3, 4) => match c.below(5) {
            0 | 1 if !strings_of_doc.is_empty() => Value::String(c.pick(strings_of_doc).clone()),
            2 => Value::String(String::new()),
            3 => Value::String(s.chars().take(c.below(s.chars().count() + 1)).collect()),
            _ => {
                Value::String(c.pick(&["../../x", "a\u{0}b", "CAM_FRONT", "LIDAR_TOP"]).to_string())
            }
        },
        _ => match c.below(9) {
            0 => Value::Null,
            1 => Value::Bool(true),
            2 => json!([]),
            3 => json!({}),
            4 => json!("x"),
            5 => number(c, None),
            6 => json!([node.clone()]),
            7 => {
                // nesting deeper than any table has (serde_json stops at 128 levels)
                let mut v = node.clone();
                for _ in 0..c.range(2, 200) {
                    v = json!([v]);
                }
                v
            }
            _ => node.clone(),
        },
    }
}

fn edit_object(c: &mut Choices, map: &mut Map<String, Value>) {
    let keys: Vec<String> = map.keys().cloned().collect();
    if keys.is_empty() {
        map.insert("unexpected".into(), json!(1));
        return;
    }
    let key = c.pick(&keys).clone();
    match c.below(3) {
        0 => {
            map.remove(&key);
        }
        1 => {
            let value = map.remove(&key).expect("present");
            map.insert(format!("{key}_"), value);
        }
        _ => {
            let value = map[&key].clone();
            map.insert("unexpected".into(), value);
        }
    }
}

fn edit_array(c: &mut Choices, items: &mut Vec<Value>) {
    if items.is_empty() {
        items.push(json!(0));
        return;
    }
    let i = c.below(items.len());
    match c.below(5) {
        0 => {
            items.remove(i);
        }
        1 => {
            let item = items[i].clone();
            items.insert(i, item);
        }
        2 => items.truncate(i),
        3 => items.reverse(),
        _ => {
            let item = items[i].clone();
            items.extend(std::iter::repeat_n(item, c.range(2, 64)));
        }
    }
}

/// One value-level mutation of a JSON document; text that does not parse gets a text one.
pub fn mutate(c: &mut Choices, bytes: &mut Vec<u8>) {
    let Ok(mut doc) = serde_json::from_slice::<Value>(bytes) else {
        super::text::mutate(c, bytes);
        return;
    };
    let mut all = Vec::new();
    pointers(&doc, String::new(), &mut all);
    let mut strings_of_doc = Vec::new();
    strings(&doc, &mut strings_of_doc);
    for _ in 0..c.range(1, 3) {
        let pointer = c.pick(&all).clone();
        let Some(node) = doc.pointer_mut(&pointer) else { continue };
        match node {
            Value::Object(map) if c.chance(1, 2) => edit_object(c, map),
            Value::Array(items) if c.chance(1, 2) => edit_array(c, items),
            _ => *node = replacement(c, node, &strings_of_doc),
        }
    }
    *bytes = if c.chance(1, 2) {
        serde_json::to_vec(&doc).expect("a Value serialises")
    } else {
        serde_json::to_vec_pretty(&doc).expect("a Value serialises")
    };
    if c.chance(1, 8) {
        // and a byte-level edit of the result (unbalanced brackets, bad UTF-8)
        super::text::mutate(c, bytes);
    }
}
