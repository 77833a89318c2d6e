//! Shared helpers for line-based text formats and for writing files safely.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};

/// Reads a whole text file; invalid UTF-8 is a format error naming the file.
pub(crate) fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    String::from_utf8(bytes).map_err(|e| {
        Error::format(
            path,
            format!(
                "not UTF-8 text (byte {} is invalid)",
                e.utf8_error().valid_up_to()
            ),
        )
    })
}

/// The lines of `text` that carry data, with their 1-based numbers: blank lines and lines
/// whose first non-blank character is `#` are skipped, surrounding whitespace is trimmed.
pub(crate) fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, line)| (i + 1, line.trim()))
        .filter(|(_, line)| !line.is_empty() && !line.starts_with('#'))
}

/// What a reader does with a bad line or a missing file it names: with no sink the first one
/// is the error returned; with a sink it is recorded there and reading goes on without it.
pub(crate) struct Skips<'a>(pub(crate) Option<&'a mut Vec<Error>>);

impl Skips<'_> {
    /// Every bad entry is an error.
    pub(crate) fn strict() -> Self {
        Skips(None)
    }

    /// `Ok` for a recorded (skipped) entry, `Err` when strict.
    pub(crate) fn skip(&mut self, error: Error) -> Result<()> {
        match &mut self.0 {
            Some(sink) => {
                sink.push(error);
                Ok(())
            }
            None => Err(error),
        }
    }
}

/// Parses exactly `N` whitespace-separated numbers from a line.
pub(crate) fn parse_numbers<const N: usize>(
    path: &Path,
    line_no: usize,
    line: &str,
    what: &str,
) -> Result<[f64; N]> {
    let mut values = [0.0; N];
    let mut fields = line.split_whitespace();
    for (i, slot) in values.iter_mut().enumerate() {
        let field = fields.next().ok_or_else(|| {
            Error::parse(
                path,
                line_no,
                format!("missing column {} of {N} ({what})", i + 1),
            )
        })?;
        *slot = parse_f64(path, line_no, field)?;
    }
    if let Some(extra) = fields.next() {
        return Err(Error::parse(
            path,
            line_no,
            format!("unexpected extra column {extra:?}: expected {N} columns ({what})"),
        ));
    }
    Ok(values)
}

/// Parses one finite number.
pub(crate) fn parse_f64(path: &Path, line_no: usize, field: &str) -> Result<f64> {
    match field.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(v) => Err(Error::parse(
            path,
            line_no,
            format!("number {v} is not finite"),
        )),
        Err(_) => Err(Error::parse(
            path,
            line_no,
            format!("{field:?} is not a number"),
        )),
    }
}

/// Writes `bytes` to `path` atomically: a temporary file in the same folder, flushed to disk,
/// then renamed over the target (and, on Unix, the folder flushed so the rename itself is
/// durable), so a crash or a kill never leaves a half-written file behind: the target holds
/// either its previous contents or the new ones. A process killed mid-write leaves its
/// temporary `.NAME.tmpPID` beside the target; the target is untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let file_name = path
        .file_name()
        .ok_or_else(|| Error::InvalidArgument(format!("{} is not a file path", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        file_name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> std::io::Result<()> {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)?;
        #[cfg(unix)]
        std::fs::File::open(dir)?.sync_all()?;
        Ok(())
    })();
    if let Err(e) = result {
        // Best effort: the temporary file is ours and useless now.
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Comments and blank lines are skipped, line numbers are 1-based.
    #[test]
    fn data_lines_skip_comments() {
        let text = "# a\n\n 1 2\n  # b\n3 4\n";
        let lines: Vec<_> = data_lines(text).collect();
        assert_eq!(lines, vec![(3, "1 2"), (5, "3 4")]);
    }

    /// Missing, extra and non-numeric columns name the line.
    #[test]
    fn number_errors_name_the_line() {
        let p = Path::new("f.txt");
        assert!(parse_numbers::<2>(p, 7, "1 2", "x").is_ok());
        let e = parse_numbers::<3>(p, 7, "1 2", "x")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("f.txt:7: missing column 3"), "{e}");
        let e = parse_numbers::<1>(p, 8, "1 2", "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.txt:8: unexpected extra column"), "{e}");
        let e = parse_numbers::<1>(p, 9, "abc", "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.txt:9: \"abc\" is not a number"), "{e}");
        assert!(parse_numbers::<1>(p, 9, "nan", "x").is_err());
    }
}
