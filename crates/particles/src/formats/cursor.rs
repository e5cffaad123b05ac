//! A bounds-checked reader over a byte slice, shared by the binary readers.
//!
//! Every read checks the remaining length first and reports a truncation as an error
//! message (the callers add the file path), so malformed files never panic. Counts taken
//! from file headers go through [`Cursor::ensure`] or [`capped_capacity`] before anything
//! is allocated, so a forged count cannot ask for terabytes.

pub(crate) struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    pub(crate) fn new(data: &'a [u8]) -> Self {
        Self { data, pos: 0 }
    }

    pub(crate) fn pos(&self) -> usize {
        self.pos
    }

    pub(crate) fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    pub(crate) fn is_at_end(&self) -> bool {
        self.pos >= self.data.len()
    }

    /// The unread bytes.
    pub(crate) fn rest(&self) -> &'a [u8] {
        &self.data[self.pos..]
    }

    pub(crate) fn peek(&self) -> Option<u8> {
        self.data.get(self.pos).copied()
    }

    /// Fails unless `count * size` more bytes remain (with overflow checked).
    pub(crate) fn ensure(&self, count: usize, size: usize, what: &str) -> Result<(), String> {
        self.ensure_for(count, size, || what.to_owned())
    }

    /// [`Cursor::ensure`] with the description built only on failure: readers that check
    /// every value name it by row, and formatting that name up front cost more than the
    /// read itself (58 % of the instructions of a binary PLY read).
    pub(crate) fn ensure_for(
        &self,
        count: usize,
        size: usize,
        what: impl FnOnce() -> String,
    ) -> Result<(), String> {
        match count.checked_mul(size) {
            Some(n) if n <= self.remaining() => Ok(()),
            _ => Err(format!(
                "truncated: {} needs {count} × {size} bytes at offset {} but only {} remain",
                what(),
                self.pos,
                self.remaining()
            )),
        }
    }

    pub(crate) fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        self.take_for(n, || what.to_owned())
    }

    /// [`Cursor::take`] with the description built only on failure (see
    /// [`Cursor::ensure_for`]).
    pub(crate) fn take_for(
        &mut self,
        n: usize,
        what: impl FnOnce() -> String,
    ) -> Result<&'a [u8], String> {
        if n > self.remaining() {
            return Err(format!(
                "truncated: {} needs {n} bytes at offset {} but only {} remain",
                what(),
                self.pos,
                self.remaining()
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub(crate) fn skip(&mut self, n: usize, what: &str) -> Result<(), String> {
        self.take(n, what).map(|_| ())
    }

    pub(crate) fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], String> {
        let s = self.take(N, what)?;
        let mut out = [0u8; N];
        out.copy_from_slice(s);
        Ok(out)
    }

    pub(crate) fn u8(&mut self, what: &str) -> Result<u8, String> {
        Ok(self.array::<1>(what)?[0])
    }

    pub(crate) fn u16_be(&mut self, what: &str) -> Result<u16, String> {
        Ok(u16::from_be_bytes(self.array(what)?))
    }

    pub(crate) fn i32_be(&mut self, what: &str) -> Result<i32, String> {
        Ok(i32::from_be_bytes(self.array(what)?))
    }

    /// Reads up to and including the next `\n`; returns the line without `\n` or `\r\n`.
    /// `None` at the end of the data; an error if the data ends inside a line.
    pub(crate) fn line(&mut self, what: &str) -> Result<Option<&'a [u8]>, String> {
        if self.is_at_end() {
            return Ok(None);
        }
        let rest = self.rest();
        match rest.iter().position(|&b| b == b'\n') {
            Some(i) => {
                self.pos += i + 1;
                let mut l = &rest[..i];
                if let Some(stripped) = l.strip_suffix(b"\r") {
                    l = stripped;
                }
                Ok(Some(l))
            }
            None => Err(format!(
                "truncated: {what} at offset {} has no end of line",
                self.pos
            )),
        }
    }

    /// Skips ASCII whitespace.
    pub(crate) fn skip_whitespace(&mut self) {
        while let Some(b) = self.peek() {
            if b.is_ascii_whitespace() {
                self.pos += 1;
            } else {
                break;
            }
        }
    }

    /// The next whitespace-separated token, or `None` at the end of the data.
    pub(crate) fn token(&mut self) -> Option<&'a [u8]> {
        self.skip_whitespace();
        let start = self.pos;
        while let Some(b) = self.peek() {
            if b.is_ascii_whitespace() {
                break;
            }
            self.pos += 1;
        }
        (self.pos > start).then(|| &self.data[start..self.pos])
    }
}

/// A capacity to reserve for `count` items read from `remaining` bytes where each item
/// needs at least `min_bytes` bytes: never more than the data could hold.
pub(crate) fn capped_capacity(count: usize, remaining: usize, min_bytes: usize) -> usize {
    count.min(remaining / min_bytes.max(1))
}

/// Shows a token from a file in an error message (lossy, shortened).
pub(crate) fn show(token: &[u8]) -> String {
    let s = String::from_utf8_lossy(token);
    if s.chars().count() > 40 {
        let short: String = s.chars().take(40).collect();
        format!("{short}…")
    } else {
        s.into_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn take_past_end_is_an_error() {
        let mut c = Cursor::new(&[1, 2, 3]);
        assert_eq!(c.take(2, "x").unwrap(), &[1, 2]);
        let e = c.take(2, "pair").unwrap_err();
        assert!(e.contains("truncated") && e.contains("pair"), "{e}");
        assert_eq!(c.u8("b").unwrap(), 3);
        assert!(c.is_at_end());
    }

    #[test]
    fn ensure_checks_overflow() {
        let c = Cursor::new(&[0; 8]);
        assert!(c.ensure(2, 4, "x").is_ok());
        assert!(c.ensure(3, 4, "x").is_err());
        assert!(c.ensure(usize::MAX, 2, "x").is_err());
    }

    #[test]
    fn lines_and_tokens() {
        let mut c = Cursor::new(b"ab c\r\n  12\t3\nend");
        assert_eq!(c.line("l").unwrap().unwrap(), b"ab c");
        assert_eq!(c.token().unwrap(), b"12");
        assert_eq!(c.token().unwrap(), b"3");
        assert!(c.line("l").is_ok()); // the rest of line "3\n" is empty
        assert!(c.line("l").is_err()); // "end" has no newline
        assert_eq!(c.token().unwrap(), b"end");
        assert!(c.token().is_none());
    }

    #[test]
    fn capacity_is_capped() {
        assert_eq!(capped_capacity(1 << 40, 100, 4), 25);
        assert_eq!(capped_capacity(3, 100, 4), 3);
        assert_eq!(capped_capacity(3, 100, 0), 3);
    }
}
