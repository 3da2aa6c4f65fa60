//! Sanitising VLM replies before parsing: code fences, prose around the
//! JSON, trailing commas, typographic or single quotes, chat-template tokens
//! and thinking blocks. Every change is recorded so the oracle can log it.
use serde_json::Value;

/// What was repaired in one reply, in order.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Repairs(pub Vec<String>);

impl Repairs {
    /// Records one repair.
    pub fn note(&mut self, what: impl Into<String>) {
        self.0.push(what.into());
    }

    /// Whether nothing needed repair.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Logs every repair at `warn`, naming the step.
    pub fn log(&self, step: &str) {
        for r in &self.0 {
            tracing::warn!(target: "vadf::hvts", "{step}: repaired VLM reply: {r}");
        }
    }
}

const STRAY_TOKENS: [&str; 8] = [
    "<|im_end|>",
    "<|im_start|>",
    "<|endoftext|>",
    "<|eot_id|>",
    "</s>",
    "<s>",
    "<|assistant|>",
    "<end_of_turn>",
];

/// Strips chat-template tokens, `<think>` blocks and code fences.
pub fn strip_noise(reply: &str, repairs: &mut Repairs) -> String {
    let mut s = reply.to_string();
    for t in STRAY_TOKENS {
        if s.contains(t) {
            s = s.replace(t, "");
            repairs.note(format!("removed stray token `{t}`"));
        }
    }
    while let (Some(a), Some(b)) = (s.find("<think>"), s.find("</think>")) {
        if b < a {
            break;
        }
        s.replace_range(a..b + "</think>".len(), "");
        repairs.note("removed a <think> block");
    }
    if s.contains("```") {
        // Keep the inside of the first fenced block when there is one.
        let parts: Vec<&str> = s.split("```").collect();
        let inner = if parts.len() >= 3 { parts[1] } else { &s };
        let inner = inner
            .strip_prefix("json")
            .or_else(|| inner.strip_prefix("JSON"))
            .or_else(|| inner.strip_prefix("text"))
            .unwrap_or(inner);
        s = inner.replace("```", "");
        repairs.note("removed code fence");
    }
    let quotes = [
        ('\u{201c}', '"'),
        ('\u{201d}', '"'),
        ('\u{2018}', '\''),
        ('\u{2019}', '\''),
    ];
    if quotes.iter().any(|(from, _)| s.contains(*from)) {
        for (from, to) in quotes {
            s = s.replace(from, &to.to_string());
        }
        repairs.note("replaced typographic quotes");
    }
    s.trim().to_string()
}

/// Removes commas directly before `]` or `}` (outside strings).
fn remove_trailing_commas(s: &str) -> (String, bool) {
    let chars: Vec<char> = s.chars().collect();
    let mut out = String::with_capacity(s.len());
    let mut in_str = false;
    let mut esc = false;
    let mut changed = false;
    for (i, &c) in chars.iter().enumerate() {
        if in_str {
            out.push(c);
            if esc {
                esc = false;
            } else if c == '\\' {
                esc = true;
            } else if c == '"' {
                in_str = false;
            }
            continue;
        }
        if c == '"' {
            in_str = true;
        }
        if c == ',' {
            let next = chars[i + 1..].iter().find(|c| !c.is_whitespace());
            if matches!(next, Some(']') | Some('}')) {
                changed = true;
                continue;
            }
        }
        out.push(c);
    }
    (out, changed)
}

/// The span from the first `open` to its matching close bracket (string-aware),
/// or to the last `close` when unbalanced.
fn json_span(s: &str, open: char, close: char) -> Option<(usize, usize)> {
    let start = s.find(open)?;
    let mut depth = 0i32;
    let mut in_str = false;
    let mut esc = false;
    for (i, c) in s[start..].char_indices() {
        if in_str {
            if esc {
                esc = false;
            } else if c == '\\' {
                esc = true;
            } else if c == '"' {
                in_str = false;
            }
            continue;
        }
        match c {
            '"' => in_str = true,
            c if c == open => depth += 1,
            c if c == close => {
                depth -= 1;
                if depth == 0 {
                    return Some((start, start + i + c.len_utf8()));
                }
            }
            _ => {}
        }
    }
    s.rfind(close)
        .filter(|&e| e > start)
        .map(|e| (start, e + 1))
}

/// Extracts and parses the JSON list in a reply, repairing what it can.
/// A JSON object wrapping a list (`{"stages": [...]}`) is unwrapped.
pub fn parse_json_list(reply: &str, repairs: &mut Repairs) -> Result<Vec<Value>, String> {
    let s = strip_noise(reply, repairs);
    let (a, b) = match (json_span(&s, '[', ']'), json_span(&s, '{', '}')) {
        (Some(l), Some(o)) if o.0 < l.0 && o.1 > l.1 => o,
        (Some(l), _) => l,
        (None, Some(o)) => o,
        (None, None) => return Err(format!("no JSON list in the reply: {}", preview(reply))),
    };
    if a > 0 || b < s.len() {
        let around = format!("{}{}", &s[..a], &s[b..]);
        if !around.trim().is_empty() {
            repairs.note(format!(
                "dropped text around the JSON: {}",
                preview(around.trim())
            ));
        }
    }
    let mut body = s[a..b].to_string();
    let (fixed, changed) = remove_trailing_commas(&body);
    if changed {
        repairs.note("removed trailing comma");
        body = fixed;
    }
    let value: Value = match serde_json::from_str(&body) {
        Ok(v) => v,
        Err(first) => {
            // Python-style single quotes.
            let swapped = body.replace('\'', "\"");
            let (swapped, _) = remove_trailing_commas(&swapped);
            match serde_json::from_str(&swapped) {
                Ok(v) => {
                    repairs.note("replaced single quotes with double quotes");
                    v
                }
                Err(_) => {
                    return Err(format!(
                        "reply is not valid JSON ({first}): {}",
                        preview(&body)
                    ))
                }
            }
        }
    };
    match value {
        Value::Array(v) => Ok(v),
        Value::Object(m) => {
            if let Some(list) = m.values().find_map(|v| v.as_array()) {
                repairs.note("unwrapped the list from a JSON object");
                Ok(list.clone())
            } else {
                repairs.note("wrapped a single JSON object into a list");
                Ok(vec![Value::Object(m)])
            }
        }
        other => Err(format!(
            "expected a JSON list, found {}",
            preview(&other.to_string())
        )),
    }
}

/// Normalises a stage name: lower case, words joined by single underscores.
pub fn normalise_name(raw: &str) -> String {
    let mut out = String::new();
    let mut pending = false;
    for c in raw.trim().chars() {
        if c.is_alphanumeric() {
            if pending && !out.is_empty() {
                out.push('_');
            }
            pending = false;
            out.extend(c.to_lowercase());
        } else {
            pending = true;
        }
    }
    out
}

/// A short preview of text for messages.
pub fn preview(s: &str) -> String {
    let one_line = s.replace('\n', "\\n");
    let head = vadf_vlm_common::excerpt::prefix(&one_line, 160);
    if head.len() < one_line.len() {
        format!("`{head}…`")
    } else {
        format!("`{one_line}`")
    }
}

/// Reads an integer from a JSON value that may be a number, a float or a
/// string ("12", "12 steps"); records a repair when it was not a plain integer.
pub fn as_int(v: &Value, key: &str, repairs: &mut Repairs) -> Option<i64> {
    match v {
        Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                Some(i)
            } else {
                let f = n.as_f64()?;
                repairs.note(format!("rounded {key} = {f} to an integer"));
                Some(f.round() as i64)
            }
        }
        Value::String(s) => {
            let digits: String = s
                .trim()
                .chars()
                .take_while(|c| c.is_ascii_digit() || *c == '-' || *c == '.')
                .collect();
            let f: f64 = digits.parse().ok()?;
            repairs.note(format!("read {key} from the string {s:?}"));
            Some(f.round() as i64)
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> (Vec<Value>, Repairs) {
        let mut r = Repairs::default();
        let v = parse_json_list(s, &mut r).unwrap();
        (v, r)
    }

    #[test]
    fn clean_json_needs_no_repair() {
        let (v, r) = parse(r#"[{"name": "a", "description": "x"}]"#);
        assert_eq!(v.len(), 1);
        assert!(r.is_empty(), "{r:?}");
    }

    #[test]
    fn code_fence_prose_trailing_comma_and_tokens() {
        let (v, r) = parse(
            "Sure! Here are the stages:\n```json\n[{\"name\": \"a\", \"description\": \"x\",},\n {\"name\": \"b\", \"description\": \"y\"},\n]\n```\nHope this helps.<|im_end|>",
        );
        assert_eq!(v.len(), 2);
        let all = r.0.join("; ");
        assert!(all.contains("code fence"), "{all}");
        assert!(all.contains("trailing comma"), "{all}");
        assert!(all.contains("<|im_end|>"), "{all}");
    }

    #[test]
    fn prose_around_unfenced_json() {
        let (v, r) = parse("The answer is [1, 2, 3] as requested.");
        assert_eq!(v.len(), 3);
        assert!(r.0.iter().any(|x| x.contains("text around")), "{r:?}");
    }

    #[test]
    fn single_quotes_and_wrapped_object() {
        let (v, r) = parse("{'stages': [{'name': 'a'}]}");
        assert_eq!(v[0]["name"], "a");
        assert!(r.0.iter().any(|x| x.contains("single quotes")));
        assert!(r.0.iter().any(|x| x.contains("unwrapped")));
    }

    #[test]
    fn think_block_and_typographic_quotes() {
        let (v, r) = parse(
            "<think>the list [9] is wrong</think>[{\u{201c}name\u{201d}: \u{201c}a\u{201d}}]",
        );
        assert_eq!(v[0]["name"], "a");
        assert_eq!(r.0.len(), 2, "{r:?}");
    }

    #[test]
    fn garbage_is_an_error() {
        let mut r = Repairs::default();
        assert!(parse_json_list("I cannot help with that.", &mut r).is_err());
        assert!(parse_json_list("[{\"name\": }]", &mut r).is_err());
    }

    #[test]
    fn names_are_normalised() {
        assert_eq!(normalise_name(" Grasp the Object "), "grasp_the_object");
        assert_eq!(normalise_name("reach-object"), "reach_object");
        assert_eq!(normalise_name("`place__it`"), "place_it");
    }

    #[test]
    fn ints_from_strings_and_floats() {
        let mut r = Repairs::default();
        assert_eq!(as_int(&serde_json::json!(12), "k", &mut r), Some(12));
        assert!(r.is_empty());
        assert_eq!(as_int(&serde_json::json!(12.6), "k", &mut r), Some(13));
        assert_eq!(
            as_int(&serde_json::json!("30 steps"), "k", &mut r),
            Some(30)
        );
        assert_eq!(r.0.len(), 2);
        assert_eq!(as_int(&serde_json::json!(null), "k", &mut r), None);
    }
}
