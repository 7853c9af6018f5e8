//! `nqr-seeder rafts --html FILE`: the operator's view as one self-contained web page
//! (no script, no file beside it), for a browser on the seeder desktop or a page any
//! web server on the farm serves. It shows every bench as a row of its slots, coloured
//! by what the seeder knows of each grow raft, the problems first, then each seeding
//! raft. The page asks the browser to reload it every minute, so a timer that rewrites
//! it (docs/deploy.md) keeps it current.

use std::collections::BTreeMap;
use std::fmt::Write;

use crate::rafts::{GrowLine, GrowerLine, RaftLine, Report, State};

/// Escape text for HTML element content and quoted attributes. Written here: five
/// replacements do not need a crate.
fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn class(state: Option<State>) -> &'static str {
    match state {
        Some(State::Matched) => "matched",
        Some(State::Guess) => "guess",
        Some(State::NoMatch) => "nomatch",
        Some(State::Waiting) => "waiting",
        Some(State::NotAligned) => "notaligned",
        None => "other",
    }
}

const STYLE: &str = "body{font:14px system-ui,sans-serif;margin:16px}\
table{border-collapse:collapse;margin:6px 0 18px}td,th{border:1px solid #bbb;padding:2px 6px;text-align:left}\
.meta{color:#555}.problems{padding:6px 10px;margin:10px 0;border-radius:4px}\
.bad{background:#fdd;border:1px solid #c00}.ok{background:#dfd;border:1px solid #080}\
.matched{background:#bfe5bf}.guess{background:#ffe08a}.nomatch{background:#ddd}\
.waiting{background:#e4ecff}.notaligned{background:#f6b8b8}.other{background:#fff;color:#777}\
.empty{background:#fafafa}.quiet{background:#f6b8b8}.legend span{padding:2px 8px;margin-right:6px;border:1px solid #bbb}";

/// The page for `report`, written at `now` (UTC, shown on it).
pub fn html(report: &Report, now: &str) -> String {
    let mut o = String::new();
    let c = &report.counts;
    let _ = writeln!(
        o,
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta http-equiv=\"refresh\" content=\"60\"><title>N-QR seeder {s}</title>\
         <style>{STYLE}</style></head><body>\n<h1>Seeder {s}</h1>\n\
         <p class=\"meta\">matching: {m}; models {models}; database {db}; written {now} UTC{age} \
         (a seeder with <code>page_file</code> set rewrites it every minute: older, it is not running)</p>",
        s = esc(&report.seeder),
        m = esc(&report.matching),
        models = esc(report.models.as_deref().unwrap_or("not recorded")),
        db = esc(&report.database),
        now = esc(now),
        age = report
            .status_age_s
            .map_or(String::new(), |a| format!("; status {a:.0} s old")),
    );
    if report.problems.is_empty() {
        o.push_str("<div class=\"problems ok\">No problems.</div>\n");
    } else {
        let _ = write!(
            o,
            "<div class=\"problems bad\"><b>{} problem(s)</b><ul>",
            report.problems.len()
        );
        for p in &report.problems {
            let _ = write!(o, "<li>{}</li>", esc(p));
        }
        o.push_str("</ul></div>\n");
    }
    let _ = writeln!(
        o,
        "<p class=\"legend\">{n} seeding rafts: <span class=\"matched\">{} matched</span>\
         <span class=\"guess\">{} best guess</span><span class=\"nomatch\">{} no match</span>\
         <span class=\"waiting\">{} waiting</span><span class=\"notaligned\">{} not aligned</span>\
         <span class=\"other\">grow raft of no seeding raft here</span></p>",
        c.matched,
        c.guess,
        c.no_match,
        c.waiting,
        c.not_aligned,
        n = c.seeding_rafts,
    );
    benches(&mut o, &report.grow_rafts, &report.growers);
    rafts(&mut o, &report.rafts);
    o.push_str("</body></html>\n");
    o
}

/// One row per grower, one cell per slot: the seeding raft each grow raft came from;
/// beside the name, its newest capture (red when quiet).
fn benches(o: &mut String, grow: &[GrowLine], growers: &[GrowerLine]) {
    let seen: BTreeMap<&str, &GrowerLine> =
        growers.iter().map(|g| (g.grower.as_str(), g)).collect();
    let mut by: BTreeMap<&str, BTreeMap<u8, &GrowLine>> = BTreeMap::new();
    for g in grow {
        by.entry(g.grower.as_str()).or_default().insert(g.slot, g);
    }
    let _ = writeln!(o, "<h2>Benches ({})</h2>", by.len());
    let Some(slots) = grow.iter().map(|g| usize::from(g.slot) + 1).max() else {
        o.push_str("<p>No grow raft heard of yet.</p>\n");
        return;
    };
    o.push_str("<table class=\"benches\"><tr><th>grower</th><th>newest capture (UTC)</th>");
    for s in 0..slots {
        let _ = write!(o, "<th>slot {s}</th>");
    }
    o.push_str("</tr>\n");
    for (grower, row) in &by {
        let (cls, last) = seen.get(grower).map_or(("", "-".to_string()), |g| {
            let cls = if g.quiet { " class=\"quiet\"" } else { "" };
            (cls, crate::rafts::date(g.last_capture_ms))
        });
        let _ = write!(
            o,
            "<tr><th>{}</th><td{cls}>{}</td>",
            esc(grower),
            esc(&last)
        );
        for s in 0..slots {
            let Some(g) = u8::try_from(s).ok().and_then(|s| row.get(&s)) else {
                o.push_str("<td class=\"empty\"></td>");
                continue;
            };
            let text = g.seeding_raft();
            let title = g.margin.map_or(String::new(), |m| format!("margin {m:.3}"));
            let _ = write!(
                o,
                "<td class=\"{}\" title=\"{}\">{}</td>",
                class(g.state),
                esc(&title),
                esc(&text)
            );
        }
        o.push_str("</tr>\n");
    }
    o.push_str("</table>\n");
}

fn rafts(o: &mut String, rafts: &[RaftLine]) {
    let _ = writeln!(o, "<h2>Seeding rafts ({})</h2>", rafts.len());
    if rafts.is_empty() {
        return;
    }
    o.push_str(
        "<table class=\"rafts\"><tr><th>seeding raft</th><th>seeded (UTC)</th><th>state</th>\
         <th>grow raft</th><th>margin</th><th>passes</th><th>note</th></tr>\n",
    );
    for r in rafts {
        let grow = r.grow_raft();
        let _ = writeln!(
            o,
            "<tr class=\"{cls}\"><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(&r.raft),
            esc(&crate::rafts::date(r.seeded_ms)),
            r.state.word(),
            esc(&grow),
            r.margin.map_or("-".into(), |m| format!("{m:.3}")),
            r.passes.map_or("-".into(), |p| p.to_string()),
            esc(&r.note),
            cls = class(Some(r.state)),
        );
    }
    o.push_str("</table>\n");
}

#[cfg(test)]
mod tests {
    use super::esc;

    #[test]
    fn text_cannot_become_markup() {
        assert_eq!(
            esc("<b onclick=\"x('y')\">&</b>"),
            "&lt;b onclick=&quot;x(&#39;y&#39;)&quot;&gt;&amp;&lt;/b&gt;"
        );
    }
}
