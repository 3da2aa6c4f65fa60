//! Reading one reply line of a JSON-lines peer (a process plugin's worker or
//! sidecar) with limits: a line longer than a cap is an error, not an
//! unbounded buffer, and a peer that trickles bytes cannot hold a read past
//! a deadline that covers the whole line.
use std::io::{BufRead, ErrorKind};
use std::time::{Duration, Instant};

/// Why no line came back.
#[derive(Debug, thiserror::Error)]
pub enum LineError {
    /// The line passed the cap before its end.
    #[error("a reply line is longer than {max} bytes (the limit); the peer is broken or not the expected program")]
    TooLong {
        /// The cap, bytes.
        max: usize,
    },
    /// The deadline passed before the line's end.
    #[error("the reply did not finish within {secs:.1} s ({got} bytes of it came)")]
    Deadline {
        /// The time allowed for the whole line, seconds.
        secs: f64,
        /// Bytes received by then.
        got: usize,
    },
    /// Reading failed.
    #[error("read failed: {0}")]
    Io(#[from] std::io::Error),
}

/// When a line must be complete, and how to make the next read wait no longer.
pub struct Deadline<'a> {
    at: Instant,
    total: Duration,
    set_read_timeout: &'a mut dyn FnMut(Duration) -> std::io::Result<()>,
}

impl<'a> Deadline<'a> {
    /// `total` from now; `set_read_timeout` is called with the time left
    /// before every read (e.g. `TcpStream::set_read_timeout`).
    pub fn after(
        total: Duration,
        set_read_timeout: &'a mut dyn FnMut(Duration) -> std::io::Result<()>,
    ) -> Self {
        Deadline {
            at: Instant::now() + total,
            total,
            set_read_timeout,
        }
    }
}

/// Reads one `\n`-terminated line of at most `max` bytes (the newline not
/// counted) and returns it without the newline; `Ok(None)` at end of input
/// before any byte. Input that ends mid-line returns what came. With a
/// `deadline`, the whole line must arrive before it. After an error the
/// stream is mid-line: the caller must not read replies from it again.
pub fn read_line_limited<R: BufRead + ?Sized>(
    r: &mut R,
    max: usize,
    mut deadline: Option<Deadline<'_>>,
) -> Result<Option<Vec<u8>>, LineError> {
    let mut line = Vec::new();
    loop {
        if let Some(d) = deadline.as_mut() {
            let left = d.at.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(expired(d, line.len()));
            }
            (d.set_read_timeout)(left)?;
        }
        let buf = match r.fill_buf() {
            Ok(b) => b,
            Err(e) if e.kind() == ErrorKind::Interrupted => continue,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                return match deadline.as_ref() {
                    Some(d) => Err(expired(d, line.len())),
                    None => Err(e.into()),
                };
            }
            Err(e) => return Err(e.into()),
        };
        if buf.is_empty() {
            return Ok((!line.is_empty()).then_some(line));
        }
        let (take, end) = match buf.iter().position(|&b| b == b'\n') {
            Some(i) => (i + 1, true),
            None => (buf.len(), false),
        };
        let content = take - usize::from(end);
        if line.len() + content > max {
            return Err(LineError::TooLong { max });
        }
        line.extend_from_slice(&buf[..content]);
        r.consume(take);
        if end {
            return Ok(Some(line));
        }
    }
}

fn expired(d: &Deadline<'_>, got: usize) -> LineError {
    LineError::Deadline {
        secs: d.total.as_secs_f64(),
        got,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{BufReader, Read};

    #[test]
    fn lines_under_the_cap_come_back_and_a_longer_one_is_an_error() {
        let mut r = BufReader::with_capacity(4, &b"{\"a\":1}\nabc\nabcdefghij\n"[..]);
        assert_eq!(
            read_line_limited(&mut r, 8, None).unwrap().unwrap(),
            b"{\"a\":1}"
        );
        assert_eq!(read_line_limited(&mut r, 8, None).unwrap().unwrap(), b"abc");
        let e = read_line_limited(&mut r, 8, None).unwrap_err();
        assert!(matches!(e, LineError::TooLong { max: 8 }), "{e}");
        let mut end = BufReader::new(&b""[..]);
        assert!(read_line_limited(&mut end, 8, None).unwrap().is_none());
    }

    /// One byte per read, each taking `delay`: a peer that trickles.
    struct Trickle {
        delay: Duration,
    }

    impl Read for Trickle {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            std::thread::sleep(self.delay);
            buf[0] = b'x';
            Ok(1)
        }
    }

    #[test]
    fn the_deadline_covers_the_whole_line_not_each_read() {
        let mut r = BufReader::new(Trickle {
            delay: Duration::from_millis(5),
        });
        let mut timeouts = Vec::new();
        let mut set = |d: Duration| {
            timeouts.push(d);
            Ok(())
        };
        let d = Deadline::after(Duration::from_millis(50), &mut set);
        let e = read_line_limited(&mut r, 1 << 20, Some(d)).unwrap_err();
        let LineError::Deadline { got, .. } = e else {
            panic!("expected the deadline, got {e}")
        };
        // Every read was quick, yet the line as a whole was cut off.
        assert!(got >= 1 && got < 1 << 20, "{got}");
        assert!(timeouts.windows(2).all(|w| w[1] <= w[0]), "{timeouts:?}");
    }
}
