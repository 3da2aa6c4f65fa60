//! The ABI fingerprint of vadf-api: a hash of its sources' tokens, comments,
//! whitespace and `#[cfg(test)]` modules left out. Any change to the code both
//! sides compile (a field, a variant, a method, a default body) changes it; a
//! doc comment, a reformat or a unit test does not. Shared with `build.rs`,
//! which bakes it in, and the tests, which check it; std only.
use std::path::{Path, PathBuf};

/// FNV-1a over the tokens of every `.rs` file under `dir`, in sorted path
/// order; each file's path (relative, `/`-separated) goes in first.
pub fn fingerprint_dir(dir: &Path) -> std::io::Result<u64> {
    let mut files = Vec::new();
    collect(dir, &mut files)?;
    files.sort();
    let mut h = Fnv::new();
    for f in files {
        let rel = f.strip_prefix(dir).unwrap_or(&f);
        let rel: Vec<String> = rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        h.token(&rel.join("/"));
        h.tokens(&std::fs::read_to_string(&f)?);
    }
    Ok(h.0)
}

/// The fingerprint of one source text (the same tokens `fingerprint_dir` hashes).
pub fn fingerprint_source(src: &str) -> u64 {
    let mut h = Fnv::new();
    h.tokens(src);
    h.0
}

fn collect(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if p.is_dir() {
            collect(&p, out)?;
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
    Ok(())
}

struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf29ce484222325)
    }

    /// One token, then 0xff (never in UTF-8), so `ab` differs from `a b`.
    fn token(&mut self, t: &str) {
        for b in t.bytes().chain([0xff]) {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x100000001b3);
        }
    }

    fn tokens(&mut self, src: &str) {
        for t in without_test_modules(tokenize(src)) {
            self.token(&t);
        }
    }
}

/// Splits Rust source into tokens: identifiers and numbers, string and char
/// literals (whole, raw and byte forms included), lifetimes, and single
/// punctuation characters. Comments (doc comments too) and whitespace go.
fn tokenize(src: &str) -> Vec<String> {
    let c: Vec<char> = src.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < c.len() {
        let start = i;
        match c[i] {
            ch if ch.is_whitespace() => {
                i += 1;
                continue;
            }
            '/' if c.get(i + 1) == Some(&'/') => {
                while i < c.len() && c[i] != '\n' {
                    i += 1;
                }
                continue;
            }
            '/' if c.get(i + 1) == Some(&'*') => {
                i = skip_block_comment(&c, i);
                continue;
            }
            '"' => i = skip_string(&c, i + 1),
            '\'' => i = skip_quote(&c, i),
            ch if is_ident(ch) => {
                while i < c.len() && is_ident(c[i]) {
                    i += 1;
                }
                let word: String = c[start..i].iter().collect();
                match (word.as_str(), c.get(i)) {
                    ("r" | "br" | "cr", Some('"' | '#')) => i = skip_raw_string(&c, i),
                    ("b" | "c", Some('"')) => i = skip_string(&c, i + 1),
                    ("b", Some('\'')) => i = skip_quote(&c, i),
                    _ => {}
                }
            }
            _ => i += 1,
        }
        out.push(c[start..i].iter().collect());
    }
    out
}

fn is_ident(ch: char) -> bool {
    ch == '_' || ch.is_alphanumeric()
}

/// Past a `/* ... */` comment starting at `i`; these nest in Rust.
fn skip_block_comment(c: &[char], mut i: usize) -> usize {
    let mut depth = 0;
    while i < c.len() {
        if c[i] == '/' && c.get(i + 1) == Some(&'*') {
            depth += 1;
            i += 2;
        } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
            depth -= 1;
            i += 2;
            if depth == 0 {
                break;
            }
        } else {
            i += 1;
        }
    }
    i
}

/// Past the closing quote of a string whose body starts at `i`.
fn skip_string(c: &[char], mut i: usize) -> usize {
    while i < c.len() {
        match c[i] {
            '\\' => i += 2,
            '"' => return i + 1,
            _ => i += 1,
        }
    }
    i
}

/// Past `r#"..."#` (any number of `#`), `i` at the first `#` or `"`.
fn skip_raw_string(c: &[char], mut i: usize) -> usize {
    let hashes = c[i..].iter().take_while(|&&ch| ch == '#').count();
    i += hashes;
    if c.get(i) != Some(&'"') {
        return i;
    }
    i += 1;
    while i < c.len() {
        if c[i] == '"'
            && c[i + 1..]
                .iter()
                .take(hashes)
                .filter(|&&x| x == '#')
                .count()
                == hashes
        {
            return i + 1 + hashes;
        }
        i += 1;
    }
    i
}

/// A char literal (`'a'`, `'\n'`, `'"'`) whole, or a lifetime's quote alone.
fn skip_quote(c: &[char], i: usize) -> usize {
    match c.get(i + 1) {
        Some('\\') => {
            let mut j = i + 2;
            while j < c.len() && c[j] != '\'' {
                j += 1;
            }
            j + 1
        }
        Some(_) if c.get(i + 2) == Some(&'\'') => i + 3,
        _ => i + 1,
    }
}

/// Drops every `#[cfg(test)] mod name { ... }`: code no plugin build compiles.
fn without_test_modules(t: Vec<String>) -> Vec<String> {
    const HEAD: [&str; 8] = ["#", "[", "cfg", "(", "test", ")", "]", "mod"];
    let mut out = Vec::with_capacity(t.len());
    let mut i = 0;
    while i < t.len() {
        let is_head = t.len() > i + HEAD.len() + 1
            && HEAD.iter().zip(&t[i..]).all(|(a, b)| a == b)
            && t[i + HEAD.len() + 1] == "{";
        if !is_head {
            out.push(t[i].clone());
            i += 1;
            continue;
        }
        let mut depth = 0;
        i += HEAD.len() + 1;
        while i < t.len() {
            match t[i].as_str() {
                "{" => depth += 1,
                "}" => depth -= 1,
                _ => {}
            }
            i += 1;
            if depth == 0 {
                break;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = r#"
        /// A doc comment.
        pub struct S { pub a: u32 }
        pub const X: &str = "http://not-a-comment";
        fn f<'a>(x: &'a str) -> char { if x.is_empty() { '"' } else { '\'' } }
    "#;

    #[test]
    fn docs_comments_whitespace_and_tests_do_not_count() {
        let edited = r#"
        //! Module docs added.
        /** A block doc, /* nested */ still a comment. */
        pub struct S {
            /// The field, now documented.
            pub a: u32 // trailing comment
        }
        pub const X: &str = "http://not-a-comment";
        fn f<'a>(x: &'a str) -> char {
            if x.is_empty() { '"' } else { '\'' }
        }
        #[cfg(test)]
        mod tests { #[test] fn t() { assert!(true); } }
        "#;
        assert_eq!(fingerprint_source(BASE), fingerprint_source(edited));
    }

    #[test]
    fn code_changes_count() {
        for changed in [
            BASE.replace("a: u32", "a: u64"),
            BASE.replace(
                "pub struct S { pub a: u32 }",
                "pub struct S { pub a: u32, pub b: u8 }",
            ),
            BASE.replace("not-a-comment", "not-a-comment-either"),
            BASE.replace("'\\''", "'x'"),
            BASE.replace("pub const", "pub(crate) const"),
        ] {
            assert_ne!(
                fingerprint_source(BASE),
                fingerprint_source(&changed),
                "{changed}"
            );
        }
    }

    #[test]
    fn tokens_are_rust_tokens() {
        let t = tokenize(r###"let s = r#"a "quoted" // b"#; b'x' 'l: loop {}"###);
        assert_eq!(
            t,
            [
                "let",
                "s",
                "=",
                r###"r#"a "quoted" // b"#"###,
                ";",
                "b'x'",
                "'",
                "l",
                ":",
                "loop",
                "{",
                "}"
            ]
        );
    }

    #[test]
    fn the_baked_fingerprint_is_this_crates() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let now = format!("{:016x}", fingerprint_dir(&dir).unwrap());
        assert_eq!(crate::abi::API_FINGERPRINT, now);
    }
}
