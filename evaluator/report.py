"""The human report of a results folder: report.md and a self-contained report.html.

Both are rendered from summary.json's figures and trials.jsonl's records, never from state of
the run, so a report can be rebuilt from a results folder alone (`python -m evaluator report`).
Plots are matplotlib PNGs, embedded in the HTML as base64 and written to figures/ for the
Markdown; trial pictures are the JPEGs the tasks wrote to images/ (`trial_pictures` chooses them).
When the single-object task stored views (views/), the report also writes view.html (evaluator.view)
and links to it.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display on servers and in workers
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from model.fileio import write_text_atomic  # noqa: E402

from .results import UNSEEN_CONTACT, ResultsStore, verdict  # noqa: E402
from .view import WORST_FIRST, write_view  # noqa: E402

MAX_BARS = 60  # objects shown in the per-object plot (the worst ones when there are more)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _rate(r: dict) -> str:
    lo, hi = r["ci95"]
    return f"{_pct(r['rate'])} ({r['successes']}/{r['trials']}, 95% CI {_pct(lo)}–{_pct(hi)})"


# --------------------------------------------------------------------------- plots


def plot_per_object(per_object: dict[str, dict], title: str) -> bytes:
    items = sorted(per_object.items(), key=lambda kv: (kv[1]["rate"], kv[0]))[:MAX_BARS]
    names = [k for k, _ in items]
    rate = np.array([v["rate"] for _, v in items])
    lo = np.array([v["ci95"][0] for _, v in items])
    hi = np.array([v["ci95"][1] for _, v in items])
    fig, ax = plt.subplots(figsize=(8, 1.2 + 0.32 * len(items)))
    y = np.arange(len(items))
    ax.barh(y, 100 * rate, xerr=100 * np.stack([rate - lo, hi - rate]), color="tab:blue", ecolor="0.4", capsize=2)
    ax.set_yticks(y, [f"{n} (n={v['trials']})" for n, (_, v) in zip(names, items)], fontsize=10)
    ax.set_xlim(0, 100)
    ax.set_xlabel("success % (bars: 95% Wilson interval)")
    more = len(per_object) - len(items)
    ax.set_title(title + (f" — {len(items)} lowest of {len(per_object)}" if more > 0 else ""))
    return _png(fig)


def plot_ap_sweep(rows: list[dict], x: str, xlabel: str) -> bytes:
    rows = sorted(rows, key=lambda r: r[x])
    xs = [r[x] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(xs, [100 * r["ap_h"] for r in rows], "o-", label="AP_H (2 cm, 5°)")
    ax.plot(xs, [100 * r["ap_e"] for r in rows], "s-", label="AP_E (2 cm, 10°)")
    ax.set_xscale("log", base=2)
    ax.set_xticks(xs, [str(v) for v in xs])
    ax.set_xlabel(xlabel)
    ax.set_ylabel("AP %")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend()
    return _png(fig)


def plot_latency(latencies_ms: list[float]) -> bytes:
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.hist(latencies_ms, bins=min(40, max(5, len(latencies_ms) // 3)), color="tab:green")
    ax.set_xlabel("POST /detect round trip (ms)")
    ax.set_ylabel("requests")
    p50, p95 = np.percentile(latencies_ms, [50, 95])
    ax.axvline(p50, color="k", ls="--", lw=1)
    ax.axvline(p95, color="r", ls=":", lw=1)
    ax.set_title(f"p50 {p50:.0f} ms, p95 {p95:.0f} ms, n={len(latencies_ms)}")
    return _png(fig)


def detect_latencies_ms(records: list[dict]) -> list[float]:
    """Every /detect round trip in the records (a clutter scene makes several)."""
    out = []
    for r in records:
        out += [1000 * t for t in r.get("timings", {}).get("detect_s", [])]
    return out


# --------------------------------------------------------------------------- document


class _Doc:
    """Builds the Markdown and the HTML side by side, so they always say the same."""

    def __init__(self, out: Path):
        self.out, self.md, self.html, self.n_fig = out, [], [], 0

    def heading(self, text: str, level: int = 2) -> None:
        self.md.append(f"{'#' * level} {text}\n")
        self.html.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def para(self, text: str) -> None:
        self.md.append(text + "\n")
        self.html.append(f"<p>{html.escape(text)}</p>")

    def code(self, text: str) -> None:
        self.md.append(f"```\n{text}\n```\n")
        self.html.append(f"<pre>{html.escape(text)}</pre>")

    def table(self, header: list[str], rows: list[list]) -> None:
        self.md.append(
            "| "
            + " | ".join(header)
            + " |\n|"
            + "---|" * len(header)
            + "\n"
            + "".join("| " + " | ".join(map(str, r)) + " |\n" for r in rows)
        )
        head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
        self.html.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")

    def link(self, rel: str, text: str) -> None:
        """A paragraph that links to a file of the results folder."""
        self.md.append(f"[{text}]({rel})\n")
        self.html.append(f'<p><a href="{html.escape(rel)}">{html.escape(text)}</a></p>')

    def figure(self, png: bytes, caption: str) -> None:
        """A plot: written to figures/ for the Markdown, embedded in the HTML."""
        self.n_fig += 1
        name = f"fig{self.n_fig:02d}.png"
        (self.out / "figures").mkdir(exist_ok=True)
        (self.out / "figures" / name).write_bytes(png)
        self._image(f"figures/{name}", png, "image/png", caption)

    def picture(self, path: Path, caption: str) -> None:
        """A picture of a trial (a JPEG in images/), linked from the Markdown, embedded in the HTML."""
        self._image(f"{path.parent.name}/{path.name}", path.read_bytes(), "image/jpeg", caption)

    def _image(self, rel: str, data: bytes, mime: str, caption: str) -> None:
        self.md.append(f"![{caption}]({rel})\n\n*{caption}*\n")
        b64 = base64.b64encode(data).decode()
        text = html.escape(caption)
        img = f'<img src="data:{mime};base64,{b64}" alt="{text}">'
        self.html.append(f"<figure>{img}<figcaption>{text}</figcaption></figure>")

    def write(self, title: str) -> tuple[Path, Path]:
        md_path, html_path = self.out / "report.md", self.out / "report.html"
        write_text_atomic(md_path, f"# {title}\n\n" + "\n".join(self.md))
        style = (
            "body{font-family:sans-serif;max-width:60em;margin:2em auto;padding:0 1em;color:#222}"
            "table{border-collapse:collapse;margin:1em 0;font-size:.92em}"
            "td,th{border:1px solid #ccc;padding:.25em .45em;text-align:left}"
            "td:last-child{overflow-wrap:anywhere}figure{margin:1em 0}img{max-width:100%;height:auto}"
            "figcaption{font-size:.95em;color:#444}"
            "pre{white-space:pre-wrap;overflow-wrap:anywhere;background:#f6f6f6;padding:.6em}"
        )
        page = (
            f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body><h1>{html.escape(title)}</h1>{''.join(self.html)}</body></html>\n"
        )
        write_text_atomic(html_path, page)
        return md_path, html_path


def _reasons_table(doc: _Doc, reasons: dict[str, int]) -> None:
    if reasons:
        doc.table(
            ["failure / error reason", "count"], [[k, v] for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])]
        )


def _touched_table(doc: _Doc, figures: dict) -> None:
    """What the hand touched in the contact failures, whether the camera had seen it, and what the fingers
    of the empty grasps closed on (records made before these were recorded have none of them)."""
    if figures.get("touched"):
        doc.table(
            ["the hand touched, before closing", "attempts"], [[k, v] for k, v in sorted(figures["touched"].items())]
        )
    if figures.get("closed_on"):
        rows = [[k, v] for k, v in sorted(figures["closed_on"].items())]
        doc.table(["an empty grasp's fingers closed on", "attempts"], rows)
    where = figures.get("unseen_contacts", {})
    if where.get("contacts"):
        doc.para(
            f"{where['unseen']} of {where['contacts']} contacts before closing were on a surface the camera did not "
            f"see (more than {1000 * UNSEEN_CONTACT:g} mm from every posted point): no check on the posted cloud "
            "could have foreseen them."
        )


def _warnings_table(doc: _Doc, warnings: dict[str, int]) -> None:
    """How many attempts executed from an answer the service gave with each warning (records made before
    warnings were recorded have none)."""
    if warnings:
        doc.table(["the service's answer warned", "attempts"], [[k, v] for k, v in warnings.items()])


def _errors_table(doc: _Doc, errors: list[dict], what: str) -> None:
    """Every error, one row each, with the object(s) it concerns and how often the trial ran."""
    if errors:
        doc.para(
            f'Every error, one row per trial ({len(errors)}); "runs" is how often the trial ran (a timeout or '
            "crash is run once more by a rerun):"
        )
        doc.table(
            [what, "trial", "error", "runs", "reason"],
            [[e[what], e["key"], e["error"], e["runs"], e["reason"]] for e in errors],
        )


def trial_pictures(store: ResultsStore) -> list[tuple[Path, str]]:
    """(picture, caption) of the first trial of each failure reason (single trials and clutter
    attempts) and of each object's worst single trial, each picture once, in that order."""
    chosen: dict[Path, str] = {}

    def add(rel: str | None, caption: str, also: str = "") -> None:
        path = store.images / rel if rel else None
        if path is not None and path.exists():
            chosen[path] = f"{chosen[path]}; {also}" if path in chosen and also else chosen.get(path, caption)

    single = store.records("single")
    seen = set()
    for r in single:
        if r["outcome"] != "success" and r.get("picture") and (r["outcome"], r["reason"]) not in seen:
            seen.add((r["outcome"], r["reason"]))
            add(r["picture"], f"{r['key']} ({r['object']}): {verdict(r)}: the first trial with this reason")
    for r in store.records("clutter"):
        for a in r.get("attempts", []):
            if a["outcome"] != "success" and a.get("picture") and ("clutter", a["reason"]) not in seen:
                seen.add(("clutter", a["reason"]))
                add(
                    a["picture"],
                    f"{r['key']} round {a['round']} ({a['object'] or 'no object'}): {verdict(a)}: "
                    "the first clutter attempt with this reason",
                )
    worst: dict[str, dict] = {}
    for r in single:
        so_far = worst.get(r["object"])
        if r.get("picture") and (so_far is None or WORST_FIRST[r["outcome"]] < WORST_FIRST[so_far["outcome"]]):
            worst[r["object"]] = r
    for name, r in sorted(worst.items()):
        add(
            r["picture"],
            f"{r['key']} ({name}): {verdict(r)}: the worst trial of {name}",
            also=f"also the worst trial of {name}",
        )
    return list(chosen.items())


def write_report(out: Path, summary: dict) -> tuple[Path, Path]:
    out = Path(out)
    store = ResultsStore(out)
    doc = _Doc(out)
    svc = summary.get("service", {})
    doc.para(
        f"Service {svc.get('url', '?')}, model {svc.get('model', '?')}"
        f"{' (marked preliminary in its card)' if svc.get('preliminary') else ''}, "
        f"checkpoint {str(svc.get('checkpoint_hash', '?'))[:16]}; seed {summary.get('seed')}."
    )

    headline = []
    if "single" in summary:
        headline += [
            ["single-object success", _rate(summary["single"]["success"]), "95.6% (3,000 attempts)"],
            ["single-object success, errors as failures", _rate(summary["single"]["success_errors_as_failures"]), "—"],
        ]
    if "clutter" in summary:
        c = summary["clutter"]
        headline += [
            ["clutter completion", _rate(c["completion"]), "85.33%"],
            ["clutter grasp success", _rate(c["grasp_success"]), "—"],
            ["clutter percent cleared", _pct(c["percent_cleared"]), "—"],
        ]
    if "ap" in summary:
        a = summary["ap"]
        where = f"{a['reference']['views']} view(s), {a['reference']['points']} points"
        card = svc.get("card_val") or {}
        on_card = (
            f" ({card.get('views')} view(s), {card.get('points')} points, {card.get('clouds')} clouds)" if card else ""
        )
        headline += [
            [f"AP_H ({where})", _pct(a["overall"]["ap_h"]), "—", _pct(card.get("ap_h")) + on_card],
            [f"AP_E ({where})", _pct(a["overall"]["ap_e"]), "—", _pct(card.get("ap_e")) + on_card],
        ]
    if headline:
        doc.heading("Headline")
        doc.table(
            ["figure", "this run", "the paper (its own sim and objects)", "model card (in process, validation)"],
            [row + [""] * (4 - len(row)) for row in headline],
        )

    prep = summary.get("prepare")
    if prep:
        doc.heading("Object preparation")
        doc.para(
            f"{prep['objects']} object(s) went through preparation in this folder (convex decomposition, cached), "
            f"{prep['prepare_s']:.0f} s of work; {len(prep['failed'])} could not be prepared, "
            "and their trials are errors."
        )
        if prep["failed"]:
            doc.table(["object", "why it could not be prepared"], [[k, v] for k, v in sorted(prep["failed"].items())])

    if "single" in summary:
        s = summary["single"]
        doc.heading("Single object")
        doc.para(
            f"Success rate: {_rate(s['success'])}; {s['errors']} trial(s) ended in an error and are not in it. "
            f"Counting errors as failures: {_rate(s['success_errors_as_failures'])}."
        )
        if s["per_object"]:
            doc.figure(plot_per_object(s["per_object"], "single-object success per object"), "Success per object")
            doc.table(
                ["object", "success (errors apart)", "errors"],
                [[k, _rate(v), v.get("errors", 0)] for k, v in sorted(s["per_object"].items())],
            )
        _reasons_table(doc, s["reasons"])
        _touched_table(doc, s)
        _warnings_table(doc, s.get("warnings", {}))
        errors = [{"object": name, **e} for name, errs in s.get("errors_by_object", {}).items() for e in errs]
        _errors_table(doc, errors, "object")

    if "clutter" in summary:
        c = summary["clutter"]
        doc.heading("Clutter removal")
        doc.para(
            f"Completion rate: {_rate(c['completion'])} (a scene is complete only when every object was removed by "
            f"a grasp). Grasp success rate: {_rate(c['grasp_success'])}. "
            f"Percent cleared: {_pct(c['percent_cleared'])}. {c['left_workspace']} object(s) left the workspace "
            f"(not cleared). {c.get('redrops', 0)} object(s) that bounced out of the tray while the piles were made "
            f"were dropped again. {c['errors']} scene(s) ended in an error "
            f"and are not in the rates; counting them as failures, completion is "
            f"{_rate(c['completion_errors_as_failures'])}."
        )
        if c.get("scenes"):
            doc.table(
                ["scene", "objects", "removed", "left workspace", "remaining", "attempts", "outcome", "reason"],
                [
                    [
                        r["key"],
                        r["n_objects"],
                        r["removed"],
                        r["left_workspace"],
                        r["remaining"],
                        r["attempts"],
                        r["outcome"],
                        r["reason"],
                    ]
                    for r in c["scenes"]
                ],
            )
        if c.get("per_object"):  # (summaries written before it was counted have none)
            doc.figure(plot_per_object(c["per_object"], "clutter grasp success per object"), "Grasp success per object")
            doc.table(
                ["object", "grasp success", "scenes it ended", "failed attempts"],
                [
                    [k, _rate(v), v["ended_scenes"], ", ".join(f"{r} {n}" for r, n in v["reasons"].items())]
                    for k, v in sorted(c["per_object"].items(), key=lambda kv: (-kv[1]["ended_scenes"], kv[1]["rate"]))
                ],
            )
        if c["left_workspace_by_object"]:
            doc.table(
                ["object", "times it left the workspace"], [[k, v] for k, v in c["left_workspace_by_object"].items()]
            )
        _reasons_table(doc, c["reasons"])
        doc.table(
            ["attempt outcome", "count"],
            [[k, v] for k, v in sorted(c["attempt_reasons"].items(), key=lambda kv: -kv[1])],
        )
        _touched_table(doc, c)
        _warnings_table(doc, c.get("warnings", {}))
        _errors_table(doc, [{**e, "objects": ", ".join(e["objects"])} for e in c["error_scenes"]], "objects")

    if "ap" in summary:
        a = summary["ap"]
        doc.heading("Grasp AP (the paper's metric)")
        doc.para(
            f"Reference setting ({a['reference']['views']} view(s), {a['reference']['points']} points): "
            f"AP_H {_pct(a['overall']['ap_h'])}, AP_E {_pct(a['overall']['ap_e'])} "
            f"over {a['overall']['clouds']} clouds; {a['errors']} error(s)."
            + (
                f" AP_P {_pct(a['overall']['ap_p'])}: the same AP with a grasp true when it holds in physics at its "
                "pose and 2 perturbed ones (5 mm, 5°), as a good label must; no labels."
                if "ap_p" in a["overall"]
                else ""
            )
        )
        for sweep, label, caption in (
            ("views", "fused views", "Table 3: AP against the number of views"),
            ("points", "points per cloud", "Table 4: AP against the number of points"),
        ):
            if len(a[sweep]) > 1:
                doc.figure(plot_ap_sweep(a[sweep], sweep, label), caption)
                doc.table(
                    ["views", "points", "AP_H", "AP_E", "clouds"],
                    [[r["views"], r["points"], _pct(r["ap_h"]), _pct(r["ap_e"]), r["clouds"]] for r in a[sweep]],
                )
        physics = "ap_p" in a["overall"]
        doc.table(
            ["object", "AP_H", "AP_E"] + (["AP_P"] if physics else []),
            [
                [k, _pct(v["ap_h"]), _pct(v["ap_e"])] + ([_pct(v.get("ap_p", 0.0))] if physics else [])
                for k, v in sorted(a["per_object"].items())
            ],
        )
        _reasons_table(doc, a["reasons"])

    latencies = detect_latencies_ms(store.records())
    if latencies:
        doc.heading("Detection latency")
        doc.figure(plot_latency(latencies), "POST /detect round-trip latency over all tasks")

    pictures = trial_pictures(store)
    if pictures:
        doc.heading("Executed grasps")
        doc.para(
            "One picture of each failure reason (the first trial that had it) and of each object's worst "
            "trial (an error before a failure before a success): the scene with the open hand at the grasp "
            "that was executed."
        )
        for path, caption in pictures:
            doc.picture(path, caption)
    if any(r.get("view") for r in store.records("single")):
        view = write_view(out)
        doc.heading("3D view")
        doc.link(
            view.name,
            f"{view.name}: the posted cloud of each pictured single-object trial with the service's grasps drawn as "
            "gripper outlines coloured by score, the executed one in green; drag to rotate, wheel to zoom "
            "(one self-contained file, works offline; rebuild it with python -m evaluator view).",
        )
    if store.commands():
        doc.heading("Commands")
        doc.code("\n".join(store.commands()))
    return doc.write("GDN grasp evaluation")
