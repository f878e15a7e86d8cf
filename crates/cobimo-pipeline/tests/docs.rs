//! The manual (the mdBook under `docs/`) and the README: the configuration reference equals
//! what the config types generate, every chapter is in the book's summary, every relative
//! link and anchor resolves, and mdBook builds the book without a warning.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Every Markdown file of the book, and the README.
fn pages() -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "md") {
                out.push(p);
            }
        }
    }
    let mut out = vec![root().join("README.md")];
    walk(&root().join("docs"), &mut out);
    out.sort();
    out
}

#[test]
fn the_configuration_reference_is_what_the_config_types_say() {
    let path = root().join("docs/configuration.md");
    let generated = cobimo_pipeline::reference::config_reference();
    if std::env::var_os("COBIMO_WRITE_DOCS").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "{} is not what the config types generate: rewrite it with \
         COBIMO_WRITE_DOCS=1 cargo test -p cobimo-pipeline --test docs",
        path.display()
    );
    // Every field says what it is.
    let bare: Vec<&str> = generated
        .lines()
        .filter(|l| l.starts_with("| `") && l.ends_with("|  |"))
        .collect();
    assert!(
        bare.is_empty(),
        "fields without documentation:\n{}",
        bare.join("\n")
    );
    // It is the real thing: sections for the nested tables, documented leaves.
    for needle in [
        "## `[dynamics]`",
        "| `members` | integer | `7` | 7 — ensemble size N (paper §C.1). |",
        "## `[learner.td3bc]`",
        "## `[rollout]`",
    ] {
        assert!(generated.contains(needle), "no {needle:?} in\n{generated}");
    }
}

/// Text with fenced code blocks and inline code spans blanked out (links there are code).
fn prose(text: &str) -> String {
    let mut out = String::new();
    let mut fenced = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            out.push('\n');
            continue;
        }
        if fenced {
            out.push('\n');
            continue;
        }
        let mut in_code = false;
        for c in line.chars() {
            if c == '`' {
                in_code = !in_code;
            }
            out.push(if in_code || c == '`' { ' ' } else { c });
        }
        out.push('\n');
    }
    out
}

/// The targets of `[text](target)` links.
fn links(text: &str) -> Vec<String> {
    let text = prose(text);
    let mut out = Vec::new();
    let mut rest = text.as_str();
    while let Some(at) = rest.find("](") {
        rest = &rest[at + 2..];
        if let Some(end) = rest.find(')') {
            out.push(rest[..end].trim().to_string());
            rest = &rest[end..];
        }
    }
    out
}

/// Heading anchors as GitHub and mdBook make them: lower case, punctuation dropped, spaces
/// to hyphens.
fn anchors(text: &str) -> BTreeSet<String> {
    prose(text)
        .lines()
        .filter(|l| l.starts_with('#'))
        .map(|l| {
            l.trim_start_matches('#')
                .trim()
                .to_lowercase()
                .chars()
                .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
                .map(|c| if c == ' ' { '-' } else { c })
                .collect()
        })
        .collect()
}

#[test]
fn every_relative_link_and_anchor_resolves() {
    let mut broken = Vec::new();
    let mut checked = 0;
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for link in links(&text) {
            if link.contains("://") || link.starts_with("mailto:") {
                continue;
            }
            checked += 1;
            let (file, anchor) = link.split_once('#').unwrap_or((&link, ""));
            let target = if file.is_empty() {
                page.clone()
            } else {
                page.parent().unwrap().join(file)
            };
            if !target.exists() {
                broken.push(format!("{}: {link} (no such file)", page.display()));
                continue;
            }
            if !anchor.is_empty()
                && target.extension().is_some_and(|x| x == "md")
                && !anchors(&std::fs::read_to_string(&target).unwrap()).contains(anchor)
            {
                broken.push(format!("{}: {link} (no such heading)", page.display()));
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
    assert!(checked > 20, "only {checked} links found");
}

#[test]
fn every_chapter_is_in_the_summary_and_every_entry_exists() {
    let docs = root().join("docs");
    let summary = std::fs::read_to_string(docs.join("SUMMARY.md")).unwrap();
    let listed: BTreeSet<PathBuf> = links(&summary).iter().map(|l| docs.join(l)).collect();
    for entry in &listed {
        assert!(entry.is_file(), "SUMMARY.md lists {}", entry.display());
    }
    for page in pages().into_iter().filter(|p| p.starts_with(&docs)) {
        if page.ends_with("SUMMARY.md") {
            continue;
        }
        let page = docs.join(page.strip_prefix(&docs).unwrap());
        assert!(
            listed.contains(&page),
            "{} is not in docs/SUMMARY.md",
            page.display()
        );
    }
}

#[test]
fn the_book_builds_without_a_warning() {
    let out = tempfile::tempdir().unwrap();
    let o = Command::new("mdbook")
        .arg("build")
        .arg(root().join("docs"))
        .arg("--dest-dir")
        .arg(out.path())
        .output()
        .expect("mdbook on PATH (cargo xtask setup installs it)");
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "mdbook build: {log}");
    assert!(
        !log.contains("WARN") && !log.contains("ERROR"),
        "mdbook build: {log}"
    );
    for page in ["index.html", "configuration.html", "guide/commands.html"] {
        assert!(out.path().join(page).is_file(), "no {page} in the book");
    }
}
