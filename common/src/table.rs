//! Numeric tables in text form: CSV with a header row (columns by name), or whitespace-separated
//! numbers without a header (columns by 1-based index), as lab data files come.

use std::fmt::Write as _;

use rayon::prelude::*;

/// A parsed table: column names (generated `col1…` when the file has no header) and columns.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub names: Vec<String>,
    pub columns: Vec<Vec<f64>>,
    pub has_header: bool,
}

/// What went wrong reading a table; line numbers are 1-based.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TableError {
    #[error("no data rows")]
    Empty,
    #[error("line {line}: {found} fields, expected {expected}")]
    FieldCount {
        line: usize,
        found: usize,
        expected: usize,
    },
    #[error("line {line}, column {column} ({name}): {text:?} is not a number")]
    NotANumber {
        line: usize,
        column: usize,
        name: String,
        text: String,
    },
    #[error("line {line}, column {column} ({name}): value is not finite")]
    NotFinite {
        line: usize,
        column: usize,
        name: String,
    },
    #[error("no column named {name:?} (columns: {available})")]
    NoSuchName { name: String, available: String },
    #[error("column {index} does not exist (the table has {count} columns, numbered from 1)")]
    NoSuchIndex { index: usize, count: usize },
    #[error("duplicate column name {0:?} in the header")]
    DuplicateName(String),
}

/// A column chosen by name or by 1-based index (`"3"` means the third column).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ColumnRef {
    Name(String),
    Index(usize),
}

impl std::str::FromStr for ColumnRef {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s.is_empty() {
            return Err("empty column name".into());
        }
        match s.parse::<usize>() {
            Ok(0) => Err("column indices start at 1".into()),
            Ok(i) => Ok(ColumnRef::Index(i)),
            Err(_) => Ok(ColumnRef::Name(s.to_string())),
        }
    }
}

impl std::fmt::Display for ColumnRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ColumnRef::Name(n) => write!(f, "{n:?}"),
            ColumnRef::Index(i) => write!(f, "{i}"),
        }
    }
}

fn split(line: &str, csv: bool) -> Vec<&str> {
    let mut fields = Vec::new();
    split_into(line, csv, &mut fields);
    fields
}

/// `str::trim`, with the common case (a printable ASCII character at each end, so nothing to
/// trim) decided from two bytes.
#[inline]
fn trim(s: &str) -> &str {
    let b = s.as_bytes();
    match (b.first(), b.last()) {
        (Some(f), Some(l)) if f.is_ascii_graphic() && l.is_ascii_graphic() => s,
        _ => s.trim(),
    }
}

/// [`split`] into a buffer the caller reuses: one allocation for a whole file, not one a line.
fn split_into<'a>(line: &'a str, csv: bool, fields: &mut Vec<&'a str>) {
    fields.clear();
    if csv {
        // A byte scan: fields are short, where `str::split`'s searcher costs more than it finds.
        let mut rest = line;
        while let Some(i) = rest.bytes().position(|b| b == b',') {
            fields.push(trim(&rest[..i]));
            rest = &rest[i + 1..];
        }
        fields.push(trim(rest));
    } else {
        fields.extend(line.split_whitespace());
    }
}

/// Below this many bytes a chunk is not worth a thread.
const MIN_CHUNK_BYTES: usize = 256 * 1024;

/// `text` cut into at most `parts` pieces of about equal length (none much shorter than
/// `min_chunk_bytes`), each ending after a newline (the last at the end of the text), so every
/// line lies whole in one piece.
fn chunks(text: &str, parts: usize, min_chunk_bytes: usize) -> Vec<&str> {
    let parts = parts.clamp(1, (text.len() / min_chunk_bytes.max(1)).max(1));
    let mut out = Vec::with_capacity(parts);
    let mut start = 0;
    for i in 1..parts {
        let target = (text.len() * i / parts).max(start);
        let end = match text.as_bytes()[target..].iter().position(|&b| b == b'\n') {
            Some(k) => target + k + 1,
            None => text.len(),
        };
        out.push(&text[start..end]);
        start = end;
    }
    out.push(&text[start..]);
    out
}

/// A chunk's columns and its number of lines, or its first bad line's error (line numbers
/// from 1 within the chunk).
type ChunkRows = Result<(Vec<Vec<f64>>, usize), TableError>;

/// The data rows' format: separator, and the column names errors are reported with.
struct Rows<'a> {
    csv: bool,
    names: &'a [String],
}

impl Rows<'_> {
    /// The rows of `chunk` (whole lines), numbered from 1 within it, and how many lines it has
    /// (its newlines, for a chunk that ends with one).
    fn parse(&self, chunk: &str) -> ChunkRows {
        let mut columns = vec![Vec::new(); self.names.len()];
        let mut fields = Vec::with_capacity(self.names.len());
        // Lines by a byte scan, as in `split_into`; a `\r` before the `\n` goes with the trim.
        let mut rest = chunk;
        let mut line_no = 0;
        while !rest.is_empty() {
            let (line, next) = match rest.bytes().position(|b| b == b'\n') {
                Some(i) => (&rest[..i], &rest[i + 1..]),
                None => (rest, ""),
            };
            rest = next;
            line_no += 1;
            let line = trim(line);
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            split_into(line, self.csv, &mut fields);
            self.push(&mut columns, line_no, &fields)?;
        }
        Ok((columns, line_no))
    }

    fn push(
        &self,
        columns: &mut [Vec<f64>],
        line: usize,
        fields: &[&str],
    ) -> Result<(), TableError> {
        let width = self.names.len();
        if fields.len() != width {
            return Err(TableError::FieldCount {
                line,
                found: fields.len(),
                expected: width,
            });
        }
        for (c, f) in fields.iter().enumerate() {
            let v: f64 = f.parse().map_err(|_| TableError::NotANumber {
                line,
                column: c + 1,
                name: self.names[c].clone(),
                text: f.to_string(),
            })?;
            if !v.is_finite() {
                return Err(TableError::NotFinite {
                    line,
                    column: c + 1,
                    name: self.names[c].clone(),
                });
            }
            columns[c].push(v);
        }
        Ok(())
    }
}

impl TableError {
    /// A chunk's error with its line number moved past `lines` earlier lines.
    fn after_line(mut self, lines: usize) -> TableError {
        if let TableError::FieldCount { line, .. }
        | TableError::NotANumber { line, .. }
        | TableError::NotFinite { line, .. } = &mut self
        {
            *line += lines;
        }
        self
    }
}

impl Table {
    /// Parses CSV (comma-separated, optional header) or whitespace-separated numbers. Blank
    /// lines and lines starting with `#` are skipped. Every cell must be a finite number.
    /// A long file's rows are parsed in chunks in parallel (rayon's pool); the columns and the
    /// error reported (the first bad line's) are the serial ones.
    pub fn parse(text: &str) -> Result<Table, TableError> {
        Table::parse_in(text, rayon::current_num_threads(), MIN_CHUNK_BYTES)
    }

    /// [`Table::parse`] with the rows in at most `parts` chunks of at least `min_chunk_bytes`.
    fn parse_in(text: &str, parts: usize, min_chunk_bytes: usize) -> Result<Table, TableError> {
        // A byte-order mark (spreadsheet exports) is not part of the first column's name.
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        // The first data line, and the text after it.
        let mut offset = 0;
        let mut first = None;
        for (i, piece) in text.split_inclusive('\n').enumerate() {
            offset += piece.len();
            let l = trim(piece);
            if !l.is_empty() && !l.starts_with('#') {
                first = Some((i + 1, l));
                break;
            }
        }
        let Some((first_no, first)) = first else {
            return Err(TableError::Empty);
        };
        let rest = &text[offset..];
        let csv = first.contains(',');
        let first_fields = split(first, csv);
        let has_header = first_fields.iter().any(|f| f.parse::<f64>().is_err());
        let width = first_fields.len();
        let names: Vec<String> = if has_header {
            first_fields.iter().map(|s| s.to_string()).collect()
        } else {
            (1..=width).map(|i| format!("col{i}")).collect()
        };
        for (i, n) in names.iter().enumerate() {
            if names[..i].contains(n) {
                return Err(TableError::DuplicateName(n.clone()));
            }
        }
        let rows = Rows { csv, names: &names };
        let mut columns = vec![Vec::new(); width];
        if !has_header {
            rows.push(&mut columns, first_no, &first_fields)?;
        }
        let chunks = chunks(rest, parts, min_chunk_bytes);
        let parsed: Vec<ChunkRows> = chunks.par_iter().map(|chunk| rows.parse(chunk)).collect();
        // Chunk-relative line numbers become the file's: the lines before a chunk are the
        // first data line's and the lines of the chunks before it (each ends with a newline).
        let mut line_before = first_no;
        for part in parsed {
            match part {
                Ok((part, lines)) => {
                    line_before += lines;
                    for (col, mut values) in columns.iter_mut().zip(part) {
                        if col.is_empty() {
                            *col = values;
                        } else {
                            col.append(&mut values);
                        }
                    }
                }
                Err(e) => return Err(e.after_line(line_before)),
            }
        }
        if columns.first().is_none_or(|c| c.is_empty()) {
            return Err(TableError::Empty);
        }
        Ok(Table {
            names,
            columns,
            has_header,
        })
    }

    pub fn rows(&self) -> usize {
        self.columns.first().map_or(0, Vec::len)
    }

    /// The index (0-based) of a column reference.
    pub fn index_of(&self, col: &ColumnRef) -> Result<usize, TableError> {
        match col {
            ColumnRef::Index(i) if *i >= 1 && *i <= self.columns.len() => Ok(i - 1),
            ColumnRef::Index(i) => Err(TableError::NoSuchIndex {
                index: *i,
                count: self.columns.len(),
            }),
            ColumnRef::Name(n) => {
                self.names
                    .iter()
                    .position(|x| x == n)
                    .ok_or_else(|| TableError::NoSuchName {
                        name: n.clone(),
                        available: self.names.join(", "),
                    })
            }
        }
    }

    pub fn column(&self, col: &ColumnRef) -> Result<&[f64], TableError> {
        Ok(&self.columns[self.index_of(col)?])
    }

    /// Appends a column (replacing one of the same name).
    pub fn with_column(mut self, name: &str, values: Vec<f64>) -> Table {
        if let Some(i) = self.names.iter().position(|n| n == name) {
            self.columns[i] = values;
        } else {
            self.names.push(name.to_string());
            self.columns.push(values);
        }
        self
    }

    /// CSV text with a header row.
    pub fn to_csv(&self) -> String {
        let mut out = String::with_capacity(self.rows() * self.columns.len() * 12);
        out.push_str(&self.names.join(","));
        out.push('\n');
        for r in 0..self.rows() {
            for (c, col) in self.columns.iter().enumerate() {
                if c > 0 {
                    out.push(',');
                }
                let _ = write!(out, "{}", col[r]);
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_csv_with_header_and_whitespace_without() {
        let t = Table::parse("t,voltage,displacement\n0,1,2\n0.1,3,4\n").unwrap();
        assert!(t.has_header);
        assert_eq!(
            t.column(&"voltage".parse().unwrap()).unwrap(),
            &[1.0, 3.0][..]
        );
        let w = Table::parse("1.8\t0\t-123.0\n  1.9 0 -120.5\n").unwrap();
        assert!(!w.has_header);
        assert_eq!(
            w.column(&ColumnRef::Index(3)).unwrap(),
            &[-123.0, -120.5][..]
        );
    }

    #[test]
    fn errors_name_line_and_column() {
        let e = Table::parse("a,b\n1,2\n3,x\n").unwrap_err();
        assert_eq!(e.to_string(), "line 3, column 2 (b): \"x\" is not a number");
        let e = Table::parse("a,b\n1,2\n3\n").unwrap_err();
        assert_eq!(e.to_string(), "line 3: 1 fields, expected 2");
        let e = Table::parse("a,b\n1,NaN\n").unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
        let t = Table::parse("a,b\n1,2\n").unwrap();
        assert!(t
            .column(&"c".parse().unwrap())
            .unwrap_err()
            .to_string()
            .contains("a, b"));
        assert!(t.column(&ColumnRef::Index(5)).is_err());
        assert!(matches!(Table::parse("# only\n\n"), Err(TableError::Empty)));
        assert!(matches!(Table::parse("a,b\n"), Err(TableError::Empty)));
    }

    #[test]
    fn chunked_parse_is_the_serial_one_rows_and_errors() {
        // Comments, blank lines, CRLF and a missing final newline across chunk boundaries.
        let mut good = String::from("# rig 3\nt,voltage,displacement\n");
        for k in 0..400 {
            good.push_str(&format!("{},{},{}\r\n", k, k * 2, -(k as f64) / 3.0));
            if k % 37 == 0 {
                good.push_str("\n# note\n  \n");
            }
        }
        good.push_str("400,800,-1");
        let bad_late = good.replace("397,794,", "397,79x,");
        let bad_early = good.replace("\n3,6,-1\r\n", "\n3,6\r\n");
        let bad_both = bad_early.replace("250,500,", "250,inf,");
        let plain = good
            .replace(',', " \t")
            .replace("t \tvoltage \tdisplacement\r\n", "");
        for text in [&good, &bad_late, &bad_early, &bad_both, &plain] {
            let serial = Table::parse_in(text, 1, 1);
            for parts in [2, 3, 7, 64] {
                let chunked = Table::parse_in(text, parts, 1);
                assert_eq!(chunked, serial, "{parts} chunks");
            }
        }
        assert_eq!(Table::parse_in(&good, 1, 1).unwrap().rows(), 401);
        let e = Table::parse_in(&bad_late, 7, 1).unwrap_err().to_string();
        let line = bad_late[..bad_late.find("397,79x").unwrap()]
            .matches('\n')
            .count()
            + 1;
        assert!(e.starts_with(&format!("line {line},")), "line {line}: {e}");
        assert!(e.contains("\"79x\""), "{e}");
        let e = Table::parse_in(&bad_both, 7, 1).unwrap_err();
        assert!(matches!(e, TableError::FieldCount { found: 2, .. }), "{e}");
    }

    #[test]
    fn chunks_end_after_a_newline_and_cover_the_text() {
        let text = "a\nbb\nccc\ndddd\n\ne";
        for parts in 1..12 {
            let c = chunks(text, parts, 1);
            assert_eq!(c.concat(), text);
            assert!(c.len() <= parts);
            // Every piece ends after a newline or at the text's end: no line is cut.
            let mut end = 0;
            for p in &c {
                end += p.len();
                assert!(
                    p.is_empty() || p.ends_with('\n') || end == text.len(),
                    "{c:?}"
                );
            }
        }
        assert_eq!(chunks(text, 8, 1000).len(), 1);
    }

    #[test]
    fn trim_is_str_trim() {
        for s in [
            "",
            " ",
            "1",
            " 1",
            "1 ",
            "\x0b1\x0c",
            "1\r",
            "\u{a0}1",
            "1\u{2003}",
            "a b",
            "#",
        ] {
            assert_eq!(trim(s), s.trim(), "{s:?}");
        }
    }

    #[test]
    fn a_byte_order_mark_is_not_part_of_the_first_name() {
        let t = Table::parse("\u{feff}t,voltage\r\n0,1\r\n1,2\r\n").unwrap();
        assert_eq!(t.names, ["t", "voltage"]);
        assert_eq!(t.column(&"t".parse().unwrap()).unwrap(), [0.0, 1.0]);
    }

    #[test]
    fn csv_round_trip() {
        let t = Table::parse("x,y\n1.5,-2\n3,4e-9\n").unwrap();
        let back = Table::parse(&t.to_csv()).unwrap();
        assert_eq!(t, back);
    }
}
