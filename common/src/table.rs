//! Numeric tables in text form: CSV with a header row (columns by name), or whitespace-separated
//! numbers without a header (columns by 1-based index), as lab data files come.

use std::fmt::Write as _;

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

/// [`split`] into a buffer the caller reuses: one allocation for a whole file, not one a line.
fn split_into<'a>(line: &'a str, csv: bool, fields: &mut Vec<&'a str>) {
    fields.clear();
    if csv {
        fields.extend(line.split(',').map(str::trim));
    } else {
        fields.extend(line.split_whitespace());
    }
}

impl Table {
    /// Parses CSV (comma-separated, optional header) or whitespace-separated numbers. Blank
    /// lines and lines starting with `#` are skipped. Every cell must be a finite number.
    pub fn parse(text: &str) -> Result<Table, TableError> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let Some((first_no, first)) = lines.next() else {
            return Err(TableError::Empty);
        };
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
        let mut columns = vec![Vec::new(); width];
        let mut push_row = |line: usize, fields: &[&str]| -> Result<(), TableError> {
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
                    name: names[c].clone(),
                    text: f.to_string(),
                })?;
                if !v.is_finite() {
                    return Err(TableError::NotFinite {
                        line,
                        column: c + 1,
                        name: names[c].clone(),
                    });
                }
                columns[c].push(v);
            }
            Ok(())
        };
        if !has_header {
            push_row(first_no, &first_fields)?;
        }
        let mut fields = Vec::with_capacity(width);
        for (no, line) in lines {
            split_into(line, csv, &mut fields);
            push_row(no, &fields)?;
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
    fn csv_round_trip() {
        let t = Table::parse("x,y\n1.5,-2\n3,4e-9\n").unwrap();
        let back = Table::parse(&t.to_csv()).unwrap();
        assert_eq!(t, back);
    }
}
