//! Volume-file headers as lists of fields, edited one by one. Also a module of
//! tests/fuzz_inputs.rs (`#[path]`).

/// `base` with `edits`: `Some` replaces a field's value, or adds the field at the end; `None`
/// removes it. MetaImage's `ElementDataFile` ends its header, so it stays last.
pub fn edited(base: &[(&str, &str)], edits: &[(&str, Option<&str>)]) -> Vec<(String, String)> {
    let mut fields: Vec<(String, String)> = base
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    for (key, value) in edits {
        match (fields.iter().position(|(k, _)| k == key), value) {
            (Some(i), Some(v)) => fields[i].1 = v.to_string(),
            (Some(i), None) => {
                fields.remove(i);
            }
            (None, Some(v)) => fields.push((key.to_string(), v.to_string())),
            (None, None) => {}
        }
    }
    if let Some(i) = fields.iter().position(|(k, _)| k == "ElementDataFile") {
        let f = fields.remove(i);
        fields.push(f);
    }
    fields
}

/// A MetaImage header: a `Key = Value` line a field.
pub fn mha_text<K: AsRef<str>, V: AsRef<str>>(fields: &[(K, V)]) -> String {
    fields
        .iter()
        .map(|(k, v)| format!("{} = {}\n", k.as_ref(), v.as_ref()))
        .collect()
}

/// 8 little-endian int16 voxels: the data of the 2x2x2 short volumes the tests' base headers
/// describe.
pub fn shorts() -> Vec<u8> {
    (0..8i16)
        .flat_map(|v| (v * 100 - 300).to_le_bytes())
        .collect()
}
