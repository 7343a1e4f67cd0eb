"""``vitrina batch``: a catalogue of products, each the whole ``vitrina run`` chain as one Ray task.

    from vitrina.batch import BatchConfig, run_catalogue
    run_catalogue("shoots/", "out/", BatchConfig(cpus_per_product=2))               # a local Ray instance
    run_catalogue("catalogue.csv", "/shared/out", BatchConfig(address="auto"))        # a running cluster

The catalogue is a folder of product folders (photos, or one video) and video files, or a CSV of
``name,source[,preset,budget_minutes]``. Each product's chain (:func:`vitrina.pipeline.run_chain`)
writes ``OUT/products/<name>/``; batch only schedules it. A product whose chain finished is skipped
(by the chain's own stage records); one that fails is recorded with its one-line reason while the
others go on; a task whose worker dies is retried by Ray (``max_retries``) and its chain resumes
from its stage records and training checkpoint; Ctrl-C cancels the tasks and a rerun continues.

Output folder: ``catalogue.json`` + ``catalogue.html`` (a row per product), ``thumbs/``,
``products/<name>/`` (the chains), ``running/<name>.json`` (the pid and host of a running task),
``batch.log``.
"""
from __future__ import annotations

import csv
import html
import json
import logging
import math
import os
import re
import signal
import socket
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from urllib.parse import quote

from vitrina.bake import PRESETS
from vitrina.configs import jsonable
from vitrina.errors import VitrinaError
from vitrina.outputs import atomic_text, check_folder, check_writable, foreign_entries, folder_kind, make_folder
from vitrina.pipeline import (LOG, REPORT_STAGE, STATE, STATIC_STAGES, Chain, Display, LoggedProgress, RunConfig,
                              run_chain)

SUMMARY, PAGE, BATCH_LOG = "catalogue.json", "catalogue.html", "batch.log"
PRODUCTS, THUMBS, RUNNING = "products", "thumbs", "running"
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v")
COLUMNS = ("name", "source", "preset", "budget_minutes")
# a product's name becomes a folder name and part of a link: no separators, no leading dot or dash
# (no "..", no hidden folders, no option-like names), nothing a file system refuses
SAFE_NAME = re.compile(r"^(?![.-])[^/\\:*?\"<>|\x00-\x1f\x7f]{1,100}(?<![ .])$")


@dataclass
class BatchConfig:
    address: str | None = None  # None: start a local Ray instance; "auto" or "ray://HOST:PORT": that cluster
    cpus_per_product: int = 1  # Ray CPUs of one product's task, and its torch / numba threads
    preset: str | None = None  # every product's asset preset (a CSV row's own wins); None: the chain's default
    budget_minutes: float | None = None  # training budget per product (a CSV row's own wins); None: the chain's
    max_retries: int = 2  # times Ray reruns a product whose worker died (killed, out of memory, node lost)
    max_size: int | None = None  # long side of the scenes' images, px; None: the chain's default
    frames: int | None = None  # frames taken from a product's video; None: the chain's default
    force: bool = False  # redo every product's every stage
    local_cpus: int | None = None  # CPUs of the local instance (default: all of this machine's)
    run: RunConfig | None = None  # the chain's settings to start from (tests, benches); the fields above apply on top
    cancel_wait_s: float = 60.0  # after Ctrl-C, how long the cancelled chains get to write their checkpoints


@dataclass
class Product:
    name: str
    source: Path
    preset: str | None = None
    budget_minutes: float | None = None
    where: str = ""  # where the catalogue names it, for error lines ("catalogue.csv line 3")


# ---- the catalogue ------------------------------------------------------------------------------------
def read_catalogue(catalogue: Path) -> list[Product]:
    """The products of a catalogue folder or CSV, validated: one line naming the entry for the first problem."""
    catalogue = Path(catalogue)
    if not catalogue.exists():
        raise VitrinaError(f"catalogue {catalogue} does not exist: give a folder of product folders or a CSV "
                           "of name,source[,preset,budget_minutes]")
    products = _read_csv(catalogue) if catalogue.is_file() else _read_folder(catalogue)
    if not products:
        raise VitrinaError(f"catalogue {catalogue} lists no products: give a folder of product folders (photos or a "
                           "video each) or a CSV of name,source[,preset,budget_minutes]")
    seen: dict[str, Product] = {}
    for product in products:
        if not SAFE_NAME.match(product.name) or product.name in (".", ".."):
            raise VitrinaError(f"{product.where}: product name {product.name!r} cannot be a folder name (no / \\ : * ? "
                               "\" < > |, no leading dot or dash, at most 100 characters); rename it")
        key = product.name.casefold()  # case-insensitive file systems would merge the two folders
        if key in seen:
            raise VitrinaError(f"{product.where}: product name {product.name!r} is also {seen[key].where}; "
                               "give each product its own name")
        seen[key] = product
        if not product.source.exists():
            raise VitrinaError(f"{product.where}: source {product.source} does not exist; fix the path "
                               "(relative paths are from the CSV's folder)")
    return products


def _read_folder(folder: Path) -> list[Product]:
    products = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            # a product folder holding just one video is that video (process takes a video's path)
            videos = [p for p in entry.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES]
            others = [p for p in entry.iterdir() if not p.name.startswith(".") and p not in videos]
            source = videos[0] if len(videos) == 1 and not others else entry
            products.append(Product(entry.name, source, where=f"{folder}/{entry.name}"))
        elif entry.suffix.lower() in VIDEO_SUFFIXES:
            products.append(Product(entry.stem, entry, where=f"{folder}/{entry.name}"))
    return products


def _read_csv(path: Path) -> list[Product]:
    if path.suffix.lower() != ".csv":
        raise VitrinaError(f"catalogue {path} is a file but not a .csv: give a CSV of name,source[,preset,"
                           "budget_minutes] or a folder of product folders")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise VitrinaError(f"catalogue {path} cannot be read as UTF-8 text ({exc}); save it as a UTF-8 CSV") from None
    products = []
    for number, row in enumerate(csv.reader(text.splitlines()), 1):
        where = f"{path.name} line {number}"
        cells = [cell.strip() for cell in row]
        if not any(cells) or cells[0].startswith("#"):
            continue
        if number == 1 and cells[0].lower() == "name":  # a header row
            continue
        if not 2 <= len(cells) <= 4:
            raise VitrinaError(f"{where}: {len(cells)} fields; expected name,source[,preset,budget_minutes]")
        name, source, preset, budget = (cells + ["", ""])[:4]
        if not name or not source:
            raise VitrinaError(f"{where}: the {'name' if not name else 'source'} is empty; expected "
                               "name,source[,preset,budget_minutes]")
        if preset and preset not in PRESETS:
            raise VitrinaError(f"{where}: preset {preset!r} is unknown; choose from: {', '.join(PRESETS)}")
        minutes = None
        if budget:
            try:
                minutes = float(budget)
                assert math.isfinite(minutes) and minutes > 0
            except (ValueError, AssertionError):
                raise VitrinaError(f"{where}: budget_minutes {budget!r} is not a positive number of minutes") from None
        source_path = Path(source).expanduser()
        if not source_path.is_absolute():
            source_path = path.parent / source_path
        products.append(Product(name, source_path, preset or None, minutes, where))
    return products


def product_config(config: BatchConfig, product: Product) -> RunConfig:
    """The chain's settings for one product: ``config.run`` (or the chain's defaults), the batch's options,
    then the catalogue row's own preset and budget."""
    run = config.run or RunConfig()
    capture = run.capture
    if config.max_size is not None:
        capture = replace(capture, max_size=config.max_size)
    if config.frames is not None:
        capture = replace(capture, frames=config.frames)
    budget = product.budget_minutes or config.budget_minutes
    train = run.train if budget is None else replace(run.train, budget_minutes=budget)
    return replace(run, capture=capture, train=train, preset=product.preset or config.preset or run.preset)


def chain_finished(source: Path, folder: Path, run: RunConfig) -> bool:
    """Whether the chain in ``folder`` finished every stage for ``source`` (its own records and outputs)."""
    if not (folder / STATE).exists():
        return False
    if run.preset not in run.size_presets:
        run = replace(run, size_presets=(*run.size_presets, run.preset))
    try:
        chain = Chain(source, folder, run, [*STATIC_STAGES, REPORT_STAGE], force=False, log=None)
    except VitrinaError:  # another input's chain, a damaged record: the task will say so
        return False
    return all(chain.done(stage) for stage in chain.stages)


# ---- one product: the body of its Ray task ------------------------------------------------------------
def run_product(name: str, source: str, folder: str, run: RunConfig, force: bool, threads: int,
                running: str) -> dict:
    """One product's chain, in a Ray worker. Returns its status and one-line reason; only a lost worker
    (which Ray retries) or a cancel ends it otherwise."""
    # torch and numba were imported with this module: their pools are capped here; the env vars reach
    # whatever starts later (subprocesses, libraries imported by the stages)
    os.environ.update({var: str(threads) for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")})
    import numba
    import torch
    from rich.console import Console

    torch.set_num_threads(threads)
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    marker = Path(running) / f"{name}.json"
    started = time.time()
    atomic_text(marker, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": started}))
    result = {"name": name, "started": started, "host": socket.gethostname(), "pid": os.getpid(),
              "threads": {"torch": torch.get_num_threads(), "numba": numba.get_num_threads()}}
    try:
        run_chain(Path(source), Path(folder), run, force=force, log=Display(Path(folder), console=Console(quiet=True)))
        result |= {"status": "done", "reason": None}
    except VitrinaError as exc:
        result |= {"status": "failed", "reason": str(exc).strip().splitlines()[0]}
    except Exception as exc:  # a bug, not the user's input: still one line, the batch goes on
        result |= {"status": "failed", "reason": f"{type(exc).__name__}: {str(exc).strip()[:200]}"}
    finally:
        marker.unlink(missing_ok=True)
    return result | {"finished": time.time()}


# ---- the batch ----------------------------------------------------------------------------------------
def check_output(out: Path, catalogue: Path) -> Path:
    """The batch folder, checked before any work: new, empty, or a batch folder vitrina wrote (continued)."""
    out = Path(out)
    target, source = out.resolve(), Path(catalogue).resolve()
    if target == source or target.is_relative_to(source) or source.is_relative_to(target):
        raise VitrinaError(f"-o {out} and the catalogue {catalogue} overlap; choose an output folder outside it")
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return check_folder(out, "catalogue", inputs=[catalogue])
    if not out.is_dir():
        raise VitrinaError(f"-o {out} is a file; give a folder")
    check_writable(out, "-o")
    if folder_kind(out) != "catalogue":
        names = sorted(p.name for p in out.iterdir())
        raise VitrinaError(f"{out} exists and is not a vitrina batch folder (it holds {', '.join(names[:3])}"
                           f"{' ...' if len(names) > 3 else ''}); choose another -o")
    foreign = foreign_entries(out, "catalogue")
    if foreign:
        raise VitrinaError(f"{out} holds files vitrina did not write ({', '.join(foreign[:3])}); move them out or "
                           "choose another -o")
    return out


def _connect(config: BatchConfig) -> bool:
    """Connect to the cluster at ``config.address``, or start a local instance (returned True: ours to stop)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    if ray.is_initialized():  # the caller's own instance (tests, notebooks): use it, leave it running
        return False
    sigterm = signal.getsignal(signal.SIGTERM)  # ray.init replaces it; vitrina's turns `kill` into Ctrl-C
    try:
        if config.address:
            ray.init(address=config.address, logging_level=logging.WARNING, log_to_driver=False)
        else:
            ray.init(num_cpus=config.local_cpus or os.cpu_count(), include_dashboard=False,
                     logging_level=logging.WARNING, log_to_driver=False, _node_ip_address="127.0.0.1",
                     object_store_memory=256 * 2 ** 20)  # tasks pass only configs and one-line results
    except Exception as exc:
        where = f"the Ray cluster at {config.address}" if config.address else "a local Ray instance"
        advice = ("start it with `ray start --head --port=6379`, or leave out --address to run here"
                  if config.address else "see /tmp/ray/session_latest/logs")
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise VitrinaError(f"cannot start {where} ({reason[:200]}); {advice}") from None
    finally:
        if threading.current_thread() is threading.main_thread() and sigterm is not None:
            signal.signal(signal.SIGTERM, sigterm)
    return not config.address


def _check_cpus(config: BatchConfig) -> None:
    import ray

    largest = max((node["Resources"].get("CPU", 0) for node in ray.nodes() if node.get("Alive")), default=0)
    if config.cpus_per_product > largest:
        raise VitrinaError(f"--cpus-per-product {config.cpus_per_product}: no Ray node has that many CPUs "
                           f"(the largest has {largest:g}); lower it")


def run_catalogue(catalogue: Path, out: Path, config: BatchConfig = BatchConfig(), log=None) -> dict:
    """``vitrina batch``: every product of ``catalogue`` through the chain into ``out``; returns the summary
    (``out/catalogue.json``). ``log``: the progress display (default: a :class:`BatchDisplay` on stderr)."""
    catalogue, out = Path(catalogue), Path(out)
    if config.cpus_per_product < 1 or config.max_retries < 0:
        raise VitrinaError("--cpus-per-product must be at least 1 and max_retries at least 0")
    if config.preset is not None and config.preset not in PRESETS:
        raise VitrinaError(f"--preset {config.preset}: unknown; choose from: {', '.join(PRESETS)}")
    if config.budget_minutes is not None and not config.budget_minutes > 0:
        raise VitrinaError(f"--budget-minutes {config.budget_minutes}: give a positive number of minutes")
    check_output(out, catalogue)
    products = read_catalogue(catalogue)
    make_folder(out, "catalogue")
    (out / RUNNING).mkdir(exist_ok=True)
    for stale in (out / RUNNING).glob("*.json"):  # from a batch that was stopped or lost
        stale.unlink(missing_ok=True)
    runs = {p.name: product_config(config, p) for p in products}
    folders = {p.name: out / PRODUCTS / p.name for p in products}
    summary = Summary(catalogue, out, products, runs, config)
    with (log or BatchDisplay(out)) as display:
        todo = []
        for p in products:
            if not config.force and chain_finished(p.source, folders[p.name], runs[p.name]):
                summary.record(p.name, {"status": "done", "reason": None, "earlier": True})
            else:
                todo.append(p)
        summary.write()
        display.begin(len(products), len(products) - len(todo))
        if todo:
            _schedule(todo, config, runs, folders, summary, display)
        display.end(summary.counts())
    return summary.write()


def _schedule(todo: list[Product], config: BatchConfig, runs: dict, folders: dict, summary: "Summary",
              display: "BatchDisplay") -> None:
    import ray

    ours = _connect(config)
    pending: dict = {}
    try:
        _check_cpus(config)
        # no runtime_env for the thread limits: it would start a second set of workers beside Ray's own
        task = ray.remote(run_product).options(num_cpus=config.cpus_per_product, max_retries=config.max_retries,
                                               name="vitrina-product")
        start = time.time()
        for p in todo:
            ref = task.remote(p.name, str(p.source.resolve()), str(folders[p.name].resolve()), runs[p.name],
                              config.force, config.cpus_per_product, str((summary.out / RUNNING).resolve()))
            pending[ref] = p
            summary.record(p.name, {"status": "queued", "reason": None, "submitted": time.time()})
        finished_now = 0
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                p = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as exc:  # retries spent on lost workers, or the task itself broke
                    result = {"status": "failed", "reason": _ray_reason(exc, config.max_retries)}
                result["received"] = time.time()
                summary.record(p.name, result)
                summary.write()
                finished_now += result["status"] == "done"
                display.finished(p.name, summary.line(p.name))
            running = {p.name: _last_line(folders[p.name] / LOG) for p in pending.values()
                       if (summary.out / RUNNING / f"{p.name}.json").exists()}
            for name in running:
                summary.mark_running(name)
            elapsed = time.time() - start
            # the finished ones' pace: products done this session per second of this session
            eta = len(pending) * elapsed / finished_now if finished_now else None
            display.update(summary.counts(), running, eta)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref)  # a KeyboardInterrupt in each running chain: training writes its checkpoint
        display.stopping(f"stopping: {len(pending)} products cancelled, waiting up to {config.cancel_wait_s:.0f} s "
                         "for their checkpoints")
        if pending:
            ray.wait(list(pending), num_returns=len(pending), timeout=config.cancel_wait_s)
        for p in pending.values():
            summary.record(p.name, {"status": "stopped", "reason": "stopped by Ctrl-C; run the batch again"})
        summary.write()
        counts = summary.counts()
        raise VitrinaError(f"interrupted: {counts['done']} of {len(summary.products)} products done, "
                           f"{len(pending)} stopped; run the same command again to continue (finished products "
                           "are kept, the stopped ones resume from their checkpoints)") from None
    finally:
        if ours:
            ray.shutdown()


def _ray_reason(exc, retries: int) -> str:
    import ray

    if isinstance(exc, ray.exceptions.OutOfMemoryError):
        return "Ray stopped its worker for lack of memory; give the product more room (fewer at once: raise " \
               "--cpus-per-product) and run the batch again"
    if isinstance(exc, (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError)):
        return f"its worker was lost {retries + 1} times ({type(exc).__name__}); run the batch again to retry it"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200] if text else ''}"


def _last_line(path: Path) -> str:
    """The last line of a product's pipeline.log, without its time stamp: what its chain is doing."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, os.fstat(f.fileno()).st_size - 2048))
            lines = f.read().decode("utf-8", "replace").strip().splitlines()
    except OSError:
        return "starting"
    return lines[-1].split(" ", 1)[-1] if lines else "starting"


# ---- the summary: catalogue.json and catalogue.html ---------------------------------------------------
class Summary:
    """A row per product: its status from this batch, its numbers from its own chain folder."""

    def __init__(self, catalogue: Path, out: Path, products: list[Product], runs: dict, config: BatchConfig):
        self.catalogue, self.out, self.products, self.runs, self.config = catalogue, out, products, runs, config
        self.status: dict[str, dict] = {p.name: {"status": "queued", "reason": None} for p in products}

    def record(self, name: str, result: dict) -> None:
        self.status[name] = self.status[name] | result

    def mark_running(self, name: str) -> None:
        if self.status[name]["status"] == "queued":
            self.status[name]["status"] = "running"

    def counts(self) -> dict:
        statuses = [s["status"] for s in self.status.values()]
        return {k: statuses.count(k) for k in ("done", "running", "queued", "failed", "stopped")} | {
            "earlier": sum(bool(s.get("earlier")) for s in self.status.values())}

    def line(self, name: str) -> str:
        row = self.row(next(p for p in self.products if p.name == name))
        if row["status"] != "done":
            return f"{name}: {row['status']}: {row['reason']}"
        psnr = "-" if row["field_psnr"] is None else f"{row['field_psnr']:.2f}"
        return f"{name}: done in {row['seconds']:.0f} s, held-out PSNR {psnr} dB, asset {row['asset_bytes'] / 2**20:.1f} MiB"

    def row(self, product: Product) -> dict:
        folder = self.out / PRODUCTS / product.name
        status = self.status[product.name]
        row = {"name": product.name, "source": str(product.source), "status": status["status"],
               "reason": status.get("reason"), "finished_earlier": bool(status.get("earlier")),
               "preset": self.runs[product.name].preset, "folder": f"{PRODUCTS}/{product.name}",
               "field_psnr": None, "field_ssim": None, "asset_psnr": None, "asset_ssim": None, "asset_bytes": None,
               "seconds": None, "report": None, "publish": None, "thumbnail": None}
        if "started" in status and "finished" in status:  # this session's timings of the task, seen from both ends
            row["task"] = {"queued_s": round(status["started"] - status["submitted"], 2),
                           "chain_s": round(status["finished"] - status["started"], 2),
                           "returned_s": round(status["received"] - status["finished"], 2),
                           "host": status.get("host"), "pid": status.get("pid"), "threads": status.get("threads")}
        state = _read_json(folder / STATE) or {}
        stages = state.get("stages", {}) if isinstance(state, dict) else {}
        if stages:
            row["seconds"] = round(sum(s.get("seconds", 0) for s in stages.values()), 1)
        if row["status"] != "done":
            return row
        report = _read_json(folder / "report.json") or {}
        held = report.get("held_out", {})
        if held.get("field"):
            row["field_psnr"], row["field_ssim"] = held["field"].get("psnr"), held["field"].get("ssim")
        row["asset_psnr"], row["asset_ssim"] = held.get("asset", {}).get("psnr"), held.get("asset", {}).get("ssim")
        asset = folder / "asset.vitrina"
        row["asset_bytes"] = asset.stat().st_size if asset.exists() else None
        row["report"] = f"{row['folder']}/report.html"
        if (folder / "publish" / "index.html").exists():  # `vitrina publish` output, when it was run there
            row["publish"] = f"{row['folder']}/publish/index.html"
        frames = held.get("asset", {}).get("frames") or []
        if frames:
            row["thumbnail"] = _thumbnail(folder / frames[0]["image"], self.out / THUMBS / f"{product.name}.png")
        return row

    def write(self) -> dict:
        rows = [self.row(p) for p in self.products]
        counts = self.counts()
        summary = {"catalogue": str(self.catalogue.resolve()), "updated": time.strftime("%Y-%m-%d %H:%M:%S"),
                   "counts": counts, "products": rows,
                   "config": jsonable({k: v for k, v in asdict(self.config).items() if k != "run"})}
        atomic_text(self.out / SUMMARY, json.dumps(summary, indent=2))
        atomic_text(self.out / PAGE, render_catalogue_html(summary))
        return summary


def _thumbnail(strip: Path, path: Path, width: int = 160) -> str | None:
    """The asset's render (the middle of the report's truth | render | error strip), ``width`` px wide."""
    from PIL import Image

    try:
        with Image.open(strip) as image:
            third = image.width // 3
            render = image.crop((third, 0, 2 * third, image.height))
            render = render.resize((width, max(1, round(render.height * width / render.width))))
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
            render.save(tmp)
            os.replace(tmp, path)
    except OSError:
        return None
    return f"{THUMBS}/{path.name}"


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def render_catalogue_html(summary: dict) -> str:
    """One page, a row per product; every name and reason escaped (they come from the user's files)."""
    def num(value, digits):
        return "-" if value is None else f"{value:.{digits}f}"

    def link(href, text):
        return f"<a href='{html.escape(quote(href), quote=True)}'>{text}</a>" if href else ""

    c = summary["counts"]
    parts = ["<!doctype html><meta charset='utf-8'><title>vitrina catalogue</title>",
             "<style>body{font:14px system-ui,sans-serif;margin:24px}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:4px 8px;text-align:left;vertical-align:middle}"
             ".failed,.stopped{color:#b00}</style>",
             f"<h1>vitrina catalogue</h1><p>{html.escape(summary['catalogue'])}: {c['done']} done, {c['failed']} failed, "
             f"{c['stopped']} stopped, {c['running'] + c['queued']} not finished; updated {summary['updated']}.</p>",
             "<table><tr><th></th><th>product</th><th>status</th><th>field PSNR, dB</th><th>SSIM</th>"
             "<th>asset PSNR, dB</th><th>SSIM</th><th>asset</th><th>time</th><th>links</th></tr>"]
    for row in summary["products"]:
        thumb = (f"<img src='{html.escape(quote(row['thumbnail']), quote=True)}' width='160' alt=''>"
                 if row["thumbnail"] else "")
        status = html.escape(row["status"]) + (f": {html.escape(row['reason'])}" if row["reason"] else "")
        size = "-" if row["asset_bytes"] is None else f"{row['asset_bytes'] / 2 ** 20:.1f} MiB"
        seconds = "-" if row["seconds"] is None else f"{row['seconds'] / 60:.1f} min"
        links = " ".join(x for x in (link(row["report"], "report"), link(row["publish"], "viewer page")) if x)
        parts.append(f"<tr><td>{thumb}</td><td>{html.escape(row['name'])}</td>"
                     f"<td class='{html.escape(row['status'])}'>{status}</td>"
                     f"<td>{num(row['field_psnr'], 2)}</td><td>{num(row['field_ssim'], 3)}</td>"
                     f"<td>{num(row['asset_psnr'], 2)}</td><td>{num(row['asset_ssim'], 3)}</td>"
                     f"<td>{size}</td><td>{seconds}</td><td>{links}</td></tr>")
    parts.append("</table>")
    return "\n".join(parts)


# ---- progress -----------------------------------------------------------------------------------------
class BatchDisplay(LoggedProgress):
    """One rich progress display for the batch: a bar of finished products (done / running / failed,
    the ETA from the finished ones' pace), a row per running product (its chain's latest line); each
    product's end is printed above it and appended to ``OUT/batch.log``."""

    log_name = BATCH_LOG

    def __init__(self, out: Path, console=None):
        super().__init__(out, console, counted=True)
        self.total = None
        self.rows: dict = {}

    def message(self, text: str) -> None:
        self._write(text)
        self.progress.console.print(text, markup=False, highlight=False)

    def begin(self, n: int, earlier: int) -> None:
        self.total = self.progress.add_task("catalogue", total=n, completed=earlier)
        self.message(f"batch: {n} products, {earlier} finished earlier (skipped), {n - earlier} to run")

    def update(self, counts: dict, running: dict[str, str], eta: float | None) -> None:
        left = "-" if eta is None else f"{eta / 60:.1f} min"
        self.progress.update(self.total, completed=counts["done"] + counts["failed"],
                             description=f"catalogue: {counts['done']} done, {counts['running']} running, "
                                         f"{counts['failed']} failed, {counts['queued']} queued; ETA {left}")
        for name, text in running.items():
            if name not in self.rows:
                self.rows[name] = self.progress.add_task(name, total=None)
            self.progress.update(self.rows[name], description=f"  {name}: {text[:80]}")

    def finished(self, name: str, line: str) -> None:
        if name in self.rows:
            self.progress.remove_task(self.rows.pop(name))
        self.message(line)

    def stopping(self, text: str) -> None:
        """On the bar and in the log only: the batch's one line on Ctrl-C is its error."""
        self._write(text)
        if self.total is not None:
            self.progress.update(self.total, description=text)

    def end(self, counts: dict) -> None:
        self.update(counts, {}, None)
