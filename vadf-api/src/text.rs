//! Cutting text for error messages and logs without splitting a character
//! (bodies of HTTP replies, lines of process plugins).

/// Bytes of a body kept in an error message.
pub const EXCERPT_BYTES: usize = 500;

/// The longest prefix of `s` of at most `max_bytes` bytes that ends on a
/// character boundary (never splits a multi-byte character).
pub fn prefix(s: &str, max_bytes: usize) -> &str {
    let mut end = max_bytes.min(s.len());
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

/// `s` itself when short, else its first [`EXCERPT_BYTES`] bytes (on a
/// character boundary) followed by `… (N bytes)`.
pub fn excerpt(s: &str) -> String {
    if s.len() <= EXCERPT_BYTES {
        s.to_string()
    } else {
        format!("{}… ({} bytes)", prefix(s, EXCERPT_BYTES), s.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_text_is_kept_whole() {
        assert_eq!(excerpt("HTTP 400: bad"), "HTTP 400: bad");
        assert_eq!(prefix("abc", 10), "abc");
    }

    #[test]
    fn multi_byte_text_at_the_cut_is_not_split() {
        // 499 ASCII bytes, then "é" (2 bytes) straddles byte 500.
        let s = format!("{}é{}", "a".repeat(EXCERPT_BYTES - 1), "阶段".repeat(100));
        let e = excerpt(&s);
        assert!(e.starts_with(&"a".repeat(EXCERPT_BYTES - 1)), "{e}");
        assert!(e.ends_with(&format!("… ({} bytes)", s.len())), "{e}");
        assert!(!e.contains('é'));
        // Three-byte characters all the way: the cut falls inside one.
        let cjk = "阶".repeat(400);
        assert_eq!(prefix(&cjk, EXCERPT_BYTES).len(), 498);
        assert_eq!(prefix(&cjk, 1), "");
    }
}
