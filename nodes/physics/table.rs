//! The two-column CSV tables of spectra and attenuation coefficients: `#` comments and blank
//! lines skipped, an optional header row that must name the expected columns (so a file in MeV
//! is not read as keV), then one `x,y` row of finite numbers per line.

use super::error::PhysicsError;

/// One data row and the line (from 1) it came from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Row {
    pub line: usize,
    pub x: f64,
    pub y: f64,
}

/// The rows of `text`; `header` is the expected header, e.g. `["energy_keV", "photons"]`.
pub(crate) fn parse(text: &str, origin: &str, header: [&str; 2]) -> Result<Vec<Row>, PhysicsError> {
    let mut rows = Vec::new();
    let mut seen_line = false;
    for (k, raw) in text.lines().enumerate() {
        let line = k + 1;
        let s = raw.trim();
        if s.is_empty() || s.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = s.split(',').map(str::trim).collect();
        let first = !seen_line;
        seen_line = true;
        if first && fields.first().is_some_and(|f| f.parse::<f64>().is_err()) {
            let named = fields.len() == 2
                && fields
                    .iter()
                    .zip(header)
                    .all(|(f, h)| f.eq_ignore_ascii_case(h));
            if !named {
                return Err(PhysicsError::table(
                    origin,
                    line,
                    format!("header `{s}`, expected `{}`", header.join(",")),
                ));
            }
            continue;
        }
        if fields.len() != 2 {
            return Err(PhysicsError::table(
                origin,
                line,
                format!(
                    "{} fields in `{s}`, expected 2 ({})",
                    fields.len(),
                    header.join(",")
                ),
            ));
        }
        let mut v = [0.0; 2];
        for (i, f) in fields.iter().enumerate() {
            v[i] = match f.parse::<f64>() {
                Ok(x) if x.is_finite() => x,
                _ => {
                    return Err(PhysicsError::table(
                        origin,
                        line,
                        format!("`{f}` ({}) is not a finite number", header[i]),
                    ));
                }
            };
        }
        rows.push(Row {
            line,
            x: v[0],
            y: v[1],
        });
    }
    if rows.is_empty() {
        return Err(PhysicsError::table(
            origin,
            text.lines().count().max(1),
            "no data rows",
        ));
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: [&str; 2] = ["energy_keV", "photons"];

    fn err(text: &str) -> String {
        parse(text, "s.csv", H).unwrap_err().to_string()
    }

    #[test]
    fn reads_rows_with_comments_header_and_blank_lines() {
        let rows = parse(
            "# c\n\nEnergy_keV, photons\n10,1.5\n 20 , 2e3 \n",
            "s.csv",
            H,
        )
        .unwrap();
        assert_eq!(
            rows,
            vec![
                Row {
                    line: 4,
                    x: 10.0,
                    y: 1.5
                },
                Row {
                    line: 5,
                    x: 20.0,
                    y: 2000.0
                }
            ]
        );
        // No header is fine too.
        assert_eq!(parse("1,2\n", "s.csv", H).unwrap().len(), 1);
    }

    #[test]
    fn bad_rows_name_file_and_line() {
        assert_eq!(
            err("energy_MeV,photons\n0.01,1\n"),
            "s.csv:1: header `energy_MeV,photons`, expected `energy_keV,photons`"
        );
        assert_eq!(
            err("# x\n10,1\n20,abc\n"),
            "s.csv:3: `abc` (photons) is not a finite number"
        );
        assert_eq!(
            err("10,1\n20,1,3\n"),
            "s.csv:2: 3 fields in `20,1,3`, expected 2 (energy_keV,photons)"
        );
        assert_eq!(
            err("10,1\nnan,1\n"),
            "s.csv:2: `nan` (energy_keV) is not a finite number"
        );
        assert_eq!(err("# only\n# comments\n"), "s.csv:2: no data rows");
        assert_eq!(err("energy_keV,photons\n"), "s.csv:1: no data rows");
    }
}
