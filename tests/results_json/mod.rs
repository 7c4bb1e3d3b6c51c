//! Checks of `results.json` in the shape `parl demo` writes (and `parl
//! experiment` per round), and of its numbers against the Markdown tables
//! the same run printed, for `tests/demo.rs` and `tests/experiment.rs`.

#![allow(dead_code)]

use std::collections::BTreeSet;

use serde_json::Value;

/// The policies, by their key.
pub const POLICIES: [&str; 5] = ["expert", "local_il", "assisted", "parl", "centralised_il"];
/// The task keys.
pub const TASKS: [&str; 4] = ["turn", "obstacle", "straight", "all"];

/// How a table prints a value: `printed = value × scale`, `digits` decimals.
#[derive(Debug, Clone, Copy)]
pub struct Unit {
    pub scale: f64,
    pub digits: i32,
}

/// Torque MAE, 4 decimals.
pub const MAE: Unit = Unit {
    scale: 1.0,
    digits: 4,
};
/// A rate printed as a percentage, 1 decimal.
pub const PERCENT: Unit = Unit {
    scale: 100.0,
    digits: 1,
};

fn keys(v: &Value) -> BTreeSet<&str> {
    v.as_object()
        .map(|o| o.keys().map(String::as_str).collect())
        .unwrap_or_default()
}

fn set<'a>(names: impl IntoIterator<Item = &'a str>) -> BTreeSet<&'a str> {
    names.into_iter().collect()
}

/// `v` is null or a number in [0, 1].
fn assert_rate(v: &Value, what: &str) {
    if !v.is_null() {
        let r = v
            .as_f64()
            .unwrap_or_else(|| panic!("{what} is not a number: {v}"));
        assert!((0.0..=1.0).contains(&r), "{what} = {r} is not in [0, 1]");
    }
}

/// Asserts `results` has exactly the documented shape for `robots` (name,
/// environment) and `seed`: every key there and no other, rates in [0, 1],
/// episodes whole and "all" three task types' worth, `rare` the
/// environment's rare task types, the expert at 0 offline.
pub fn assert_shape(results: &Value, robots: &[(String, String)], seed: u64) {
    assert_eq!(
        keys(results),
        set(["seed", "commit", "wall_s", "robots", "style_fidelity"]),
        "top level of {results}"
    );
    let style = &results["style_fidelity"];
    if !style.is_null() {
        assert_eq!(
            keys(style),
            robots.iter().map(|(n, _)| n.as_str()).collect(),
            "style_fidelity"
        );
        for (name, _) in robots {
            let r = &style[name];
            assert_eq!(
                keys(r),
                set(["real_recognised", "painted_recognised", "paintings"]),
                "style_fidelity of {name}"
            );
            assert_rate(&r["real_recognised"], &format!("{name} real_recognised"));
            assert_rate(
                &r["painted_recognised"],
                &format!("{name} painted_recognised"),
            );
            assert!(
                r["paintings"].as_u64().is_some_and(|n| n > 0),
                "{name}: {r}"
            );
        }
    }
    assert_eq!(results["seed"].as_u64(), Some(seed));
    let commit = results["commit"].as_str().unwrap_or_default();
    assert!(!commit.is_empty(), "no commit");
    assert!(results["wall_s"].as_f64().is_some_and(|s| s > 0.0));
    assert_eq!(
        keys(&results["robots"]),
        robots.iter().map(|(n, _)| n.as_str()).collect(),
        "robots"
    );
    for (name, env) in robots {
        let robot = &results["robots"][name];
        assert_eq!(keys(robot), set(["rare", "policies"]), "{name}");
        let rare: Vec<&str> = robot["rare"]
            .as_array()
            .unwrap_or_else(|| panic!("{name}: rare is not a list"))
            .iter()
            .map(|t| t.as_str().unwrap_or_default())
            .collect();
        let expected: Vec<&str> = parl_sim::environments::by_name(env)
            .map(|e| e.rare_tasks.iter().map(|t| t.as_str()).collect())
            .unwrap_or_default();
        assert_eq!(rare, expected, "{name}: rare task types of {env}");
        assert_eq!(keys(&robot["policies"]), set(POLICIES), "{name}");
        for policy in POLICIES {
            let p = &robot["policies"][policy];
            assert_eq!(keys(p), set(TASKS), "{name} {policy}");
            for task in TASKS {
                let cell = &p[task];
                let what = format!("{name} {policy} {task}");
                assert_eq!(
                    keys(cell),
                    set([
                        "mae",
                        "error_rate",
                        "closed_loop_failure_rate",
                        "closed_loop_episodes"
                    ]),
                    "{what}"
                );
                assert!(cell["mae"].is_null() || cell["mae"].as_f64().is_some_and(|m| m >= 0.0));
                assert_rate(&cell["error_rate"], &format!("{what} error_rate"));
                assert_rate(
                    &cell["closed_loop_failure_rate"],
                    &format!("{what} closed_loop_failure_rate"),
                );
                assert_eq!(
                    cell["closed_loop_failure_rate"].is_null(),
                    cell["closed_loop_episodes"].is_null(),
                    "{what}: a rate comes with its episodes"
                );
                if !cell["closed_loop_episodes"].is_null() {
                    let n = cell["closed_loop_episodes"].as_u64();
                    let per_task = p["turn"]["closed_loop_episodes"].as_u64();
                    let expected = if task == "all" {
                        per_task.map(|n| 3 * n)
                    } else {
                        per_task
                    };
                    assert!(n.is_some_and(|n| n > 0) && n == expected, "{what}: {n:?}");
                }
                if policy == "expert" {
                    assert_eq!(cell["mae"].as_f64(), Some(0.0), "{what}");
                    assert_eq!(cell["error_rate"].as_f64(), Some(0.0), "{what}");
                }
            }
        }
    }
}

/// The cell of policy `policy`, task `task`, field `field` of robot `robot`.
pub fn value<'a>(
    results: &'a Value,
    robot: &str,
    policy: &str,
    task: &str,
    field: &str,
) -> &'a Value {
    &results["robots"][robot]["policies"][policy][task][field]
}

/// Asserts the printed `cell` is `json` printed in `unit`: "–" for null,
/// else the same number to the printed digits.
pub fn assert_printed(cell: &str, json: &Value, unit: Unit, what: &str) {
    if json.is_null() {
        assert_eq!(cell, "–", "{what}: unmeasured in results.json");
        return;
    }
    let v = json
        .as_f64()
        .unwrap_or_else(|| panic!("{what}: {json} is not a number"));
    assert_printed_number(cell, v, unit, what);
}

/// Asserts `cell` prints `v` (a value in results.json units) in `unit`.
pub fn assert_printed_number(cell: &str, v: f64, unit: Unit, what: &str) {
    let printed: f64 = cell
        .parse()
        .unwrap_or_else(|_| panic!("{what}: {cell:?} is not a number (results.json: {v})"));
    // Half a unit of the last printed digit, and f32 rounding.
    let tolerance = 0.5 * 10f64.powi(-unit.digits) + 1e-6 * unit.scale;
    assert!(
        (printed - v * unit.scale).abs() <= tolerance,
        "{what}: the table prints {cell}, results.json has {v}"
    );
}

/// A Markdown table: its header cells and its rows' cells (the separator
/// left out), bold marks removed.
#[derive(Debug, Clone)]
pub struct Table {
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

impl Table {
    /// The index of the column headed `name`.
    pub fn column(&self, name: &str) -> usize {
        self.header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column {name:?} in {:?}", self.header))
    }

    /// The one row whose first cells are `key`.
    pub fn row(&self, key: &[&str]) -> &Vec<String> {
        let matches = |r: &&Vec<String>| {
            r.len() >= key.len() && key.iter().zip(r.iter()).all(|(k, c)| k == c)
        };
        let rows: Vec<&Vec<String>> = self.rows.iter().filter(matches).collect();
        assert_eq!(rows.len(), 1, "rows {key:?} in {:?}", self.header);
        rows[0]
    }
}

fn cells(line: &str) -> Vec<String> {
    line.trim()
        .trim_matches('|')
        .split('|')
        .map(|c| c.trim().trim_matches('*').to_owned())
        .collect()
}

/// The tables of the section of `md` under the first heading that starts
/// with `heading` (up to the next heading), in order.
pub fn tables_under(md: &str, heading: &str) -> Vec<Table> {
    let mut lines = md
        .lines()
        .skip_while(|l| !(l.starts_with('#') && l.contains(heading)));
    assert!(lines.next().is_some(), "no heading {heading:?}");
    let mut tables = Vec::new();
    let mut current: Vec<&str> = Vec::new();
    for line in lines.take_while(|l| !l.starts_with('#')).chain([""]) {
        if line.starts_with('|') {
            current.push(line);
        } else if !current.is_empty() {
            let table = std::mem::take(&mut current);
            tables.push(Table {
                header: cells(table[0]),
                rows: table.iter().skip(2).map(|l| cells(l)).collect(),
            });
        }
    }
    tables
}

/// The first table under `heading`.
pub fn table_under(md: &str, heading: &str) -> Table {
    tables_under(md, heading)
        .into_iter()
        .next()
        .unwrap_or_else(|| panic!("no table under {heading:?}"))
}

/// The text after `prefix` up to the next backtick: `Commit: `X`` → X.
pub fn quoted_after<'a>(md: &'a str, prefix: &str) -> &'a str {
    let start = md
        .find(prefix)
        .unwrap_or_else(|| panic!("no {prefix:?} in the report"))
        + prefix.len();
    md[start..].split('`').next().unwrap_or_default()
}
