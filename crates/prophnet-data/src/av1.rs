//! Argoverse 1 motion-forecasting sequences (one CSV per sequence) → typed
//! [`Scenario`]s, map-free, and the writer of the same format (synthetic data, tests).
//!
//! Format (SPEC, AV1): `TIMESTAMP, TRACK_ID, OBJECT_TYPE, X, Y, CITY_NAME`, 10 Hz, 50
//! steps (20 on the test split); the file stem is the integer sequence id. Steps are
//! the rank of the sorted unique timestamps; t0 = step 19. `AGENT` is the focal track,
//! `AV` (a vehicle) and `OTHERS` are neighbours; `OTHERS` (and `AGENT`, whose class
//! the files do not give) get [`ObjectType::Others`].
//!
//! The files hold positions only. Velocity and heading are derived per track, inside
//! the history (steps ≤ t0) and inside the future separately, so that no input ever
//! sees a position after t0 (see [`derive_kinematics`]).

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{DataError, Result};
use crate::scenario::{ObjectCategory, ObjectType, Scenario, Track, TrackState, MAX_COORDINATE};

/// History steps T of AV1 (2 s at 10 Hz): t0 = step 19.
pub const AV1_HISTORY_STEPS: usize = 20;
/// The current step t0 of every AV1 sequence.
pub const AV1_CURRENT_STEP: usize = AV1_HISTORY_STEPS - 1;
/// Steps of a training/validation sequence (5 s): H = 30 after t0.
pub const AV1_SEQUENCE_STEPS: usize = 50;
/// The AV's track id in every AV1 file.
pub const AV1_AV_TRACK_ID: &str = "00000000-0000-0000-0000-000000000000";
/// Seconds per step.
pub const AV1_STEP_SECONDS: f64 = 0.1;
/// Columns every AV1 CSV must have (`CITY_NAME` is read when present).
pub const AV1_REQUIRED_COLUMNS: [&str; 5] = ["TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y"];
/// Velocity is the displacement over up to this many steps back (0.3 s), which
/// averages the tracker's position noise.
pub const VELOCITY_WINDOW_STEPS: usize = 3;
/// Below this speed (m/s) a heading from the velocity is noise: the last moving
/// heading is held instead.
pub const MOVING_SPEED: f64 = 1.0;

/// `<integer>.csv` → the sequence id.
pub fn sequence_id_of(path: &Path) -> Option<u64> {
    if path.extension()?.to_str()? != "csv" {
        return None;
    }
    path.file_stem()?.to_str()?.parse().ok()
}

/// Whether `path` is named like an AV1 sequence file (`<integer>.csv`).
pub fn is_av1_csv(path: &Path) -> bool {
    sequence_id_of(path).is_some()
}

/// Splits one CSV line into fields (RFC 4180: fields may be quoted, `""` inside a
/// quoted field is one quote). AV1 files quote nothing, but a file re-saved by a
/// spreadsheet or pandas may.
fn split_csv_line(line: &str) -> std::result::Result<Vec<String>, String> {
    let line = line.strip_suffix('\r').unwrap_or(line);
    let mut fields = Vec::new();
    let mut field = String::new();
    let mut chars = line.chars().peekable();
    let mut quoted = false;
    let mut at_field_start = true;
    while let Some(c) = chars.next() {
        match (quoted, c) {
            (false, '"') if at_field_start => quoted = true,
            (true, '"') if chars.peek() == Some(&'"') => {
                chars.next();
                field.push('"');
            }
            (true, '"') => quoted = false,
            (false, ',') => {
                fields.push(std::mem::take(&mut field));
                at_field_start = true;
                continue;
            }
            (_, c) => field.push(c),
        }
        at_field_start = false;
    }
    if quoted {
        return Err("unterminated quoted field".into());
    }
    fields.push(field);
    Ok(fields)
}

/// One parsed row.
struct Row {
    timestamp: f64,
    track: usize,
    position: [f64; 2],
}

/// The columns an AV1 CSV's header names (indices into each record).
struct Columns {
    width: usize,
    timestamp: usize,
    track_id: usize,
    object_type: usize,
    x: usize,
    y: usize,
    city: Option<usize>,
}

/// The rows of a sequence, parsed: track ids and kinds in order of appearance, one
/// [`Row`] per line, the city of the first line that names one.
#[derive(Default)]
struct ParsedRows {
    track_ids: Vec<String>,
    track_types: Vec<&'static str>,
    rows: Vec<Row>,
    city: Option<String>,
}

/// Reads one AV1 sequence CSV. Errors name the file and, for a bad value, its line
/// and column; a sequence without exactly one `AGENT`, with fewer than 20 or more
/// than 50 steps, or whose `AGENT` is not observed at t0 is refused.
pub fn load_av1_csv(path: &Path) -> Result<Scenario> {
    let sequence_id = sequence_id_of(path).ok_or_else(|| {
        DataError::invalid(
            path,
            "an AV1 sequence file is named `<sequence id>.csv` (an integer)",
        )
    })?;
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    let text = String::from_utf8(bytes)
        .map_err(|e| DataError::invalid(path, format!("not a UTF-8 text file: {e}")))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let columns = parse_header(path, lines.next().map(|(_, line)| line))?;
    let parsed = parse_rows(path, &columns, lines)?;
    let focal = the_agent(path, &parsed)?;
    let (stamps, warnings) = timestamp_steps(path, &parsed.rows)?;
    let tracks = build_tracks(path, &parsed, &stamps)?;
    let ParsedRows {
        track_ids, city, ..
    } = parsed;
    if tracks[focal].state_at(AV1_CURRENT_STEP).is_none() {
        return Err(DataError::invalid(
            path,
            format!(
                "the AGENT track {} has no row at t0 (step {AV1_CURRENT_STEP})",
                track_ids[focal]
            ),
        ));
    }
    Ok(Scenario {
        scenario_id: sequence_id.to_string(),
        city,
        focal_track_id: track_ids[focal].clone(),
        map_id: None,
        slice_id: None,
        start_timestamp: stamps.first().copied(),
        end_timestamp: stamps.last().copied(),
        num_timestamps: Some(AV1_SEQUENCE_STEPS),
        tracks,
        warnings,
    })
}

/// The header line's columns: the required ones must be there; `CITY_NAME` is read
/// when present.
fn parse_header(path: &Path, header: Option<&str>) -> Result<Columns> {
    let headers: Vec<String> = match header {
        Some(line) => split_csv_line(line)
            .map_err(|message| DataError::invalid(path, format!("line 1: {message}")))?,
        None => Vec::new(),
    };
    let column = |name: &str| headers.iter().position(|h| h.trim() == name);
    let mut indices = [0usize; 5];
    for (slot, name) in indices.iter_mut().zip(AV1_REQUIRED_COLUMNS) {
        *slot = column(name).ok_or_else(|| DataError::Column {
            path: path.to_path_buf(),
            column: name.into(),
            message: format!(
                "missing (an AV1 sequence has the columns {}, CITY_NAME; found {})",
                AV1_REQUIRED_COLUMNS.join(", "),
                if headers.is_empty() {
                    "an empty file".to_string()
                } else {
                    headers.join(", ")
                }
            ),
        })?;
    }
    let [timestamp, track_id, object_type, x, y] = indices;
    Ok(Columns {
        width: headers.len(),
        timestamp,
        track_id,
        object_type,
        x,
        y,
        city: column("CITY_NAME"),
    })
}

/// Every data line as a [`Row`]: numbers finite and within ±[`MAX_COORDINATE`], a
/// known object type that a track keeps, a non-empty track id.
fn parse_rows<'t>(
    path: &Path,
    columns: &Columns,
    lines: impl Iterator<Item = (usize, &'t str)>,
) -> Result<ParsedRows> {
    let mut parsed = ParsedRows::default();
    let mut track_index: BTreeMap<String, usize> = BTreeMap::new();
    for (line_index, text_line) in lines {
        let line = line_index + 1; // 1-based
        let record = split_csv_line(text_line)
            .map_err(|message| DataError::invalid(path, format!("line {line}: {message}")))?;
        if record.len() != columns.width {
            return Err(DataError::invalid(
                path,
                format!(
                    "line {line}: {} fields but the header has {}",
                    record.len(),
                    columns.width
                ),
            ));
        }
        let field = |col: usize| record.get(col).map_or("", |f| f.trim());
        let number = |col: usize, name: &str| -> Result<f64> {
            let text = field(col);
            let value: f64 = text.parse().map_err(|_| DataError::Column {
                path: path.to_path_buf(),
                column: name.into(),
                message: format!("line {line}: `{text}` is not a number"),
            })?;
            if !value.is_finite() {
                return Err(DataError::Column {
                    path: path.to_path_buf(),
                    column: name.into(),
                    message: format!("line {line}: non-finite value {text}"),
                });
            }
            // −0 is 0: the steps are the sorted unique timestamps, and a signed zero
            // would sort apart from 0 but compare equal to it.
            Ok(value + 0.0)
        };
        let timestamp = number(columns.timestamp, "TIMESTAMP")?;
        let x = number(columns.x, "X")?;
        let y = number(columns.y, "Y")?;
        for (value, name) in [(x, "X"), (y, "Y")] {
            if value.abs() > MAX_COORDINATE {
                return Err(DataError::Column {
                    path: path.to_path_buf(),
                    column: name.into(),
                    message: format!("line {line}: {value} is beyond ±{MAX_COORDINATE:e} m"),
                });
            }
        }
        let kind = match field(columns.object_type) {
            "AGENT" => "AGENT",
            "AV" => "AV",
            "OTHERS" => "OTHERS",
            other => {
                return Err(DataError::Column {
                    path: path.to_path_buf(),
                    column: "OBJECT_TYPE".into(),
                    message: format!("line {line}: `{other}` is not AGENT, AV or OTHERS"),
                })
            }
        };
        let id = field(columns.track_id);
        if id.is_empty() {
            return Err(DataError::Column {
                path: path.to_path_buf(),
                column: "TRACK_ID".into(),
                message: format!("line {line}: empty track id"),
            });
        }
        let track = match track_index.get(id) {
            Some(&index) => {
                if parsed.track_types[index] != kind {
                    return Err(DataError::Column {
                        path: path.to_path_buf(),
                        column: "OBJECT_TYPE".into(),
                        message: format!(
                            "line {line}: track {id} is {kind} here but {} before",
                            parsed.track_types[index]
                        ),
                    });
                }
                index
            }
            None => {
                track_index.insert(id.to_owned(), parsed.track_ids.len());
                parsed.track_ids.push(id.to_owned());
                parsed.track_types.push(kind);
                parsed.track_ids.len() - 1
            }
        };
        if parsed.city.is_none() {
            parsed.city = columns
                .city
                .map(|c| field(c).to_owned())
                .filter(|c| !c.is_empty());
        }
        parsed.rows.push(Row {
            timestamp,
            track,
            position: [x, y],
        });
    }
    Ok(parsed)
}

/// The one `AGENT` track (its index).
fn the_agent(path: &Path, parsed: &ParsedRows) -> Result<usize> {
    let track_ids = &parsed.track_ids;
    let agents: Vec<usize> = (0..track_ids.len())
        .filter(|&i| parsed.track_types[i] == "AGENT")
        .collect();
    match agents.as_slice() {
        [one] => Ok(*one),
        [] => Err(DataError::invalid(
            path,
            "no AGENT track (AV1 sequences have exactly one)",
        )),
        several => Err(DataError::invalid(
            path,
            format!(
                "{} AGENT tracks ({} and {}); AV1 sequences have exactly one",
                several.len(),
                track_ids[several[0]],
                track_ids[several[1]]
            ),
        )),
    }
}

/// The sequence's steps: the sorted unique timestamps (a step is a timestamp's rank),
/// between 20 and 50 of them; a warning when there are neither 50 nor 20.
fn timestamp_steps(path: &Path, rows: &[Row]) -> Result<(Vec<f64>, Vec<String>)> {
    // Steps = rank of the sorted unique timestamps.
    let mut stamps: Vec<f64> = rows.iter().map(|r| r.timestamp).collect();
    stamps.sort_by(f64::total_cmp);
    stamps.dedup();
    let steps = stamps.len();
    if steps < AV1_HISTORY_STEPS {
        return Err(DataError::invalid(
            path,
            format!("{steps} timestamps; an AV1 sequence has at least the {AV1_HISTORY_STEPS} history steps"),
        ));
    }
    if steps > AV1_SEQUENCE_STEPS {
        return Err(DataError::invalid(
            path,
            format!("{steps} timestamps; an AV1 sequence has at most {AV1_SEQUENCE_STEPS} (5 s at 10 Hz)"),
        ));
    }
    let mut warnings = Vec::new();
    if steps != AV1_SEQUENCE_STEPS && steps != AV1_HISTORY_STEPS {
        warnings.push(format!(
            "{steps} timestamps (AV1 sequences have 50, or 20 on the test split): the future after step {} is masked",
            steps - 1
        ));
    }
    Ok((stamps, warnings))
}

/// Each track's states at its steps (rows sorted by step, two rows at one step
/// refused), velocity and heading derived from the positions, the AGENT focal, full
/// neighbours scored.
fn build_tracks(path: &Path, parsed: &ParsedRows, stamps: &[f64]) -> Result<Vec<Track>> {
    let (track_ids, track_types) = (&parsed.track_ids, &parsed.track_types);
    let steps = stamps.len();
    let step_of = |timestamp: f64| {
        stamps
            .binary_search_by(|s| s.total_cmp(&timestamp))
            .expect("timestamp among the unique ones")
    };
    let mut states: Vec<Vec<TrackState>> = vec![Vec::new(); track_ids.len()];
    for row in &parsed.rows {
        let timestep = step_of(row.timestamp);
        states[row.track].push(TrackState {
            timestep,
            observed: timestep <= AV1_CURRENT_STEP,
            position: row.position,
            heading: 0.0,
            velocity: [0.0, 0.0],
        });
    }
    let mut tracks = Vec::with_capacity(track_ids.len());
    for (index, mut track_states) in states.into_iter().enumerate() {
        track_states.sort_by_key(|s| s.timestep);
        if let Some(pair) = track_states
            .windows(2)
            .find(|w| w[0].timestep == w[1].timestep)
        {
            return Err(DataError::invalid(
                path,
                format!(
                    "track {} has two rows at timestamp {} (step {})",
                    track_ids[index], stamps[pair[0].timestep], pair[0].timestep
                ),
            ));
        }
        derive_history_and_future(&mut track_states);
        let full = track_states.len() == steps;
        let (object_type, category) = match track_types[index] {
            "AGENT" => (ObjectType::Others, ObjectCategory::Focal),
            "AV" => (ObjectType::Vehicle, full_category(full)),
            _ => (ObjectType::Others, full_category(full)),
        };
        tracks.push(Track {
            track_id: track_ids[index].clone(),
            object_type,
            category,
            states: track_states,
        });
    }
    Ok(tracks)
}

/// A neighbour observed at every step of the sequence is a training target
/// (scored); one that starts late, ends early or skips steps is not.
fn full_category(full: bool) -> ObjectCategory {
    if full {
        ObjectCategory::Scored
    } else {
        ObjectCategory::Unscored
    }
}

/// Velocity and heading of consecutive states of one track (sorted, one part: the
/// history or the future), from positions only:
/// - velocity at a state = displacement from the earliest state within
///   [`VELOCITY_WINDOW_STEPS`] steps before it, divided by the elapsed time (gaps
///   count); the first state of the part looks forward the same way; a lone state
///   has velocity 0;
/// - heading = direction of that velocity when the speed is at least
///   [`MOVING_SPEED`]; a slower state holds the heading of the last moving state
///   (or, before any, of the first one); a track that never moves in the part
///   faces along its overall displacement, or 0 (east) when it did not move at all.
pub fn derive_kinematics(states: &mut [TrackState]) {
    let n = states.len();
    if n == 0 {
        return;
    }
    for i in 0..n {
        let step = states[i].timestep;
        let back = (0..i).find(|&j| step - states[j].timestep <= VELOCITY_WINDOW_STEPS);
        let pair = match back {
            Some(j) => Some((j, i)),
            None => (i + 1..n)
                .rev()
                .find(|&k| states[k].timestep - step <= VELOCITY_WINDOW_STEPS)
                .map(|k| (i, k)),
        };
        states[i].velocity = match pair {
            Some((from, to)) => {
                let dt = (states[to].timestep - states[from].timestep) as f64 * AV1_STEP_SECONDS;
                [
                    (states[to].position[0] - states[from].position[0]) / dt,
                    (states[to].position[1] - states[from].position[1]) / dt,
                ]
            }
            None => [0.0, 0.0],
        };
    }
    let moving_heading = |s: &TrackState| {
        let speed = s.velocity[0].hypot(s.velocity[1]);
        (speed >= MOVING_SPEED).then(|| s.velocity[1].atan2(s.velocity[0]))
    };
    let first_moving = states.iter().find_map(moving_heading);
    let fallback = first_moving.unwrap_or_else(|| {
        let (first, last) = (states[0].position, states[n - 1].position);
        let (dx, dy) = (last[0] - first[0], last[1] - first[1]);
        if dx.hypot(dy) > 0.5 {
            dy.atan2(dx)
        } else {
            0.0
        }
    });
    let mut held = fallback;
    for state in states.iter_mut() {
        if let Some(heading) = moving_heading(state) {
            held = heading;
        }
        state.heading = held;
    }
}

/// Velocity and heading of a track's states (sorted by step), derived inside the
/// history (steps ≤ t0) and inside the future separately: no input sees a position
/// after t0.
fn derive_history_and_future(states: &mut [TrackState]) {
    let split = states.partition_point(|s| s.timestep <= AV1_CURRENT_STEP);
    let (history, future) = states.split_at_mut(split);
    derive_kinematics(history);
    derive_kinematics(future);
}

/// The sequence played backwards, as sequence `sequence_id`: step t becomes step
/// 49 − t of every track (positions only; velocity and heading are derived again when
/// the written file is read). A reversed drive is a plausible drive along the same path
/// the other way — a map-free training augmentation that doubles the trajectories.
/// Velocity and heading are derived as the reader derives them (history and future
/// apart), so writing the result and reading it back gives the same scenario.
/// The focal agent must be observed at all 50 steps (a test-split file has no future to
/// turn into a history); other tracks keep whatever steps they had, reversed.
pub fn time_reversed(scenario: &Scenario, sequence_id: u64, path: &Path) -> Result<Scenario> {
    let last = AV1_SEQUENCE_STEPS - 1;
    let focal_steps = scenario.focal_track().map_or(0, |t| {
        t.states.iter().filter(|s| s.timestep <= last).count()
    });
    if focal_steps != AV1_SEQUENCE_STEPS {
        return Err(DataError::invalid(
            path,
            format!(
                "the AGENT is observed at {focal_steps} of the {AV1_SEQUENCE_STEPS} steps; only a complete sequence can be reversed"
            ),
        ));
    }
    let mut reversed = scenario.clone();
    reversed.scenario_id = sequence_id.to_string();
    for track in &mut reversed.tracks {
        track.states.retain(|s| s.timestep <= last);
        for state in &mut track.states {
            state.timestep = last - state.timestep;
            state.observed = state.timestep <= AV1_CURRENT_STEP;
        }
        track.states.reverse();
        derive_history_and_future(&mut track.states);
    }
    reversed.warnings.clear();
    Ok(reversed)
}

/// AV2's current step t0 (50 history steps at 10 Hz) and its timeline (110 steps).
const AV2_CURRENT_STEP: usize = 49;
const AV2_TIMELINE_STEPS: usize = 110;

/// An AV1 sequence placed on AV2's timeline, for training an AV2-shaped model on AV1's
/// real motion (`FeatureConfig::av1_in_av2_timeline`): every step moves 30 later, so
/// AV1's t0 (step 19) is AV2's (step 49). The 2 s of history fill the last 20 of AV2's
/// 50 history steps and the 3 s of future the first 30 of its 60 future steps; the
/// steps before and after are unobserved, i.e. masked like any missing step. Every
/// track becomes a [`ObjectType::Vehicle`]: AV1's files give no class, and its
/// forecasting targets are vehicles. The scene has no map, as AV1's never has.
pub fn in_av2_timeline(scenario: &Scenario) -> Scenario {
    let offset = AV2_CURRENT_STEP - AV1_CURRENT_STEP;
    let mut placed = scenario.clone();
    for track in &mut placed.tracks {
        track.object_type = ObjectType::Vehicle;
        track
            .states
            .retain(|s| s.timestep + offset < AV2_TIMELINE_STEPS);
        for state in &mut track.states {
            state.timestep += offset;
        }
    }
    placed.num_timestamps = Some(AV2_TIMELINE_STEPS);
    placed
}

/// Writes a scenario in the AV1 CSV format: steps `first_step..first_step + steps`
/// of every track become rows (timestamps 0.1 s apart from `start_timestamp`), the
/// focal track is `AGENT`, a track with id [`AV1_AV_TRACK_ID`] is `AV`, the rest
/// `OTHERS`. Used to make AV1-format data from synthetic scenes.
pub fn write_av1_csv(
    scenario: &Scenario,
    first_step: usize,
    steps: usize,
    path: &Path,
) -> Result<()> {
    let mut text = String::from("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n");
    let city = scenario.city.as_deref().unwrap_or("PIT");
    let start = scenario.start_timestamp.unwrap_or(315_968_000.0);
    let mut rows: Vec<(usize, String)> = Vec::new();
    for track in &scenario.tracks {
        let kind = if track.track_id == scenario.focal_track_id {
            "AGENT"
        } else if track.track_id == AV1_AV_TRACK_ID {
            "AV"
        } else {
            "OTHERS"
        };
        for state in &track.states {
            if !(first_step..first_step + steps).contains(&state.timestep) {
                continue;
            }
            let step = state.timestep - first_step;
            rows.push((
                step,
                format!(
                    "{:.6},{},{kind},{},{},{city}\n",
                    start + step as f64 * AV1_STEP_SECONDS,
                    track.track_id,
                    state.position[0],
                    state.position[1]
                ),
            ));
        }
    }
    rows.sort_by_key(|(step, _)| *step);
    for (_, row) in rows {
        text.push_str(&row);
    }
    crate::atomic::write_atomic(path, text.as_bytes()).map_err(|e| DataError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(timestep: usize, x: f64, y: f64) -> TrackState {
        TrackState {
            timestep,
            observed: true,
            position: [x, y],
            heading: 0.0,
            velocity: [0.0, 0.0],
        }
    }

    #[test]
    fn csv_lines_split_with_quotes() {
        assert_eq!(split_csv_line("1,a,AGENT").unwrap(), ["1", "a", "AGENT"]);
        assert_eq!(
            split_csv_line("\"1\",\"a,\"\"b\",,x\r").unwrap(),
            ["1", "a,\"b", "", "x"]
        );
        assert!(split_csv_line("\"open,1").is_err());
    }

    #[test]
    fn kinematics_of_a_straight_track_with_a_gap() {
        // 10 m/s north-east at 45°, step 3 missing.
        let v = 10.0 / 2f64.sqrt();
        let mut states: Vec<TrackState> = [0, 1, 2, 4, 5]
            .iter()
            .map(|&s| state(s, s as f64 * v * 0.1, s as f64 * v * 0.1))
            .collect();
        derive_kinematics(&mut states);
        for s in &states {
            assert!((s.velocity[0] - v).abs() < 1e-9, "{s:?}");
            assert!((s.heading - std::f64::consts::FRAC_PI_4).abs() < 1e-9);
        }
    }

    #[test]
    fn a_stopping_track_holds_its_heading_and_a_parked_one_faces_east() {
        // Moving west, then stopped for 5 steps.
        let mut states: Vec<TrackState> =
            (0..10).map(|s| state(s, -(s.min(4) as f64), 0.0)).collect();
        derive_kinematics(&mut states);
        assert!(states
            .iter()
            .all(|s| (s.heading.abs() - std::f64::consts::PI).abs() < 1e-9));
        assert!(states[9].velocity[0].abs() < 1e-9);
        let mut parked: Vec<TrackState> = (0..5).map(|s| state(s, 3.0, 4.0)).collect();
        derive_kinematics(&mut parked);
        assert!(parked
            .iter()
            .all(|s| s.heading == 0.0 && s.velocity == [0.0, 0.0]));
        let mut lone = vec![state(7, 1.0, 1.0)];
        derive_kinematics(&mut lone);
        assert_eq!(lone[0].velocity, [0.0, 0.0]);
    }
}
