#!/usr/bin/env python
"""Training epochs from a bucket ten times bigger than the local cache (issue 25): the shard-aware sampler
(``ShardDataset.epoch_sampler``: ``EpochSampler(order="shard_blocks")`` prefetched) against the uniform shuffle,
beside a warm local epoch, on moto's S3 API on loopback, directly and behind a delaying proxy.

    .venv/bin/python benchmarks/bench_bucket_epoch.py [--scenes 100] [--epochs 3] [--latency-ms 20] [--mbps 20]
        [--workers 2] [--batch-size 2] [--uniform-epochs 1] [--uniform-samples 300] [--out result.json]

The catalog: a store of ``--scenes`` small scenes (20 frames, the tests' 128² features, setting ``none``), one shard
each, built once on local disk and uploaded into a bucket. Every row reads it back through ``tests/cache/proxy.py`` (a
counting HTTP proxy in its own process; the ``delayed`` rows add ``--latency-ms`` before every request and pace all
response bodies through one ``--mbps`` MB/s link) with ``ShardLoader`` (``--workers`` processes started before the
clock, each with its store client made: ``ShardDataset.connect``), a fresh local cache of 10 % of the shard bytes an
epoch reads, and a thread sampling what the local cache holds (its files, and on disk: allocated blocks plus evicted
files a reader still has open). Rows: ``warm local`` (a local cache with room for everything, filled by one epoch first:
every read a local file); ``shard-aware`` (the window ``shard_window`` picks; ``--epochs`` passes); ``shard-aware, no
prefetch`` (the same order, the reader fetching each shard itself: what the prefetch thread hides); ``uniform``
(``order="uniform"``, ``--uniform-epochs`` of ``--uniform-samples`` samples each: it refetches nearly a shard per
sample, so a whole epoch takes minutes; its rate and bytes per sample read are what compare). ``fetched`` is GET bytes
of shard files over the shard bytes of the samples read. A shared, noisy 2-core machine: compare rows of one run only.
``files`` / ``blocks`` / ``+open``: the most the local cache held over its bound, as file bytes, as allocated blocks,
and with the blocks of evicted files a worker still had open. Below the projection: issue 24's cold epoch before and
after the compact cache, from the saved runs that ``bucket_epoch_layout.json`` records (copied into this run's result).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
# issue 24's cold epochs before and after the compact cache: entries extracted from saved runs (layout_entry)
LAYOUT_RECORD = REPO / "benchmarks" / "bucket_epoch_layout.json"

from tests.cache.bucket_epoch import build_into, epoch_parts, run_epochs, through, write_bucket_catalog  # noqa: E402
from tests.cache.proxy import delaying_proxy  # noqa: E402
from tests.cache.s3 import DUMMY_ENV, PIDS, S3, moto_server, new_bucket  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--cold-runs", type=int, default=2, help="more one-epoch shard-aware runs, each from an empty "
                    "local cache (the cold epoch's spread)")  # fmt: skip
    ap.add_argument("--uniform-epochs", type=int, default=1)
    ap.add_argument("--uniform-samples", type=int, default=300, help="a uniform epoch stops after these samples")
    ap.add_argument("--latency-ms", type=float, default=20.0)
    ap.add_argument("--mbps", type=float, default=20.0, help="the delayed link's MB/s")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--skip-plain-uniform", action="store_true", help="no uniform row on the plain proxy")
    ap.add_argument("--skip-delayed-uniform", action="store_true", help="no uniform row behind the delaying proxy")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-bucket-epoch-"))
    result: dict = {k: v for k, v in vars(args).items() if k != "out"}
    try:
        catalog = write_bucket_catalog(tmp, args.scenes)
        with contextlib.ExitStack() as stack:
            endpoint = stack.enter_context(moto_server())
            os.environ.update(DUMMY_ENV)
            os.environ["AWS_ENDPOINT_URL"] = endpoint
            s3 = S3(endpoint, new_bucket(endpoint))
            t = time.perf_counter()
            build_into(s3, catalog, tmp)  # a local build uploaded: the objects a build into the bucket writes
            result["build_s"] = time.perf_counter() - t
            parts = epoch_parts(s3)
            total = sum(parts.values())
            bound = total // 10
            result.update(parts=len(parts), epoch_bytes=total, bound=bound)
            print(f"(built {args.scenes} shards in {result['build_s']:.0f} s: {total:,} bytes an epoch reads)",
                  file=sys.stderr)  # fmt: skip
            plain = stack.enter_context(delaying_proxy(endpoint))
            delayed = stack.enter_context(delaying_proxy(endpoint, args.latency_ms, args.mbps))
            result["store"] = store_rate(s3, plain, sorted(parts)[:100])
            rows = []

            def row(name: str, proxy: str, **kw) -> None:
                local = str(tmp / f"local-{len(rows)}")
                run = run_epochs(through(catalog, proxy), s3.url(), proxy, local, workers=args.workers,
                                 batch_size=args.batch_size, cpu_of={"moto": PIDS[endpoint], "proxy": PIDS[proxy]},
                                 **kw)  # fmt: skip
                rows.append({"name": name, **dataclasses.asdict(run)})
                shutil.rmtree(local, ignore_errors=True)
                eps = ", ".join(f"{e.seconds:.1f} s ({e.shard_bytes / total:.2f}x)" for e in run.epochs)
                print(f"({name}: window {run.window}, {eps}, disk {run.max_disk / run.bound:.2f}x bound)",
                      file=sys.stderr)  # fmt: skip

            row("warm local", plain, bound=20 * total, epochs=3, order="uniform")
            row("shard-aware", plain, bound=bound, epochs=args.epochs)
            for _ in range(args.cold_runs):
                row("shard-aware, cold", plain, bound=bound, epochs=1)
            if not args.skip_plain_uniform:
                row("uniform", plain, bound=bound, epochs=args.uniform_epochs, order="uniform",
                    max_samples=args.uniform_samples)  # fmt: skip
            row("delayed: warm local", delayed, bound=20 * total, epochs=3, order="uniform")
            row("delayed: shard-aware", delayed, bound=bound, epochs=args.epochs)
            for _ in range(args.cold_runs):
                row("delayed: shard-aware, cold", delayed, bound=bound, epochs=1)
            row("delayed: shard-aware, no prefetch", delayed, bound=bound, epochs=min(2, args.epochs), prefetch=False)
            if not args.skip_delayed_uniform:
                row("delayed: uniform", delayed, bound=bound, epochs=args.uniform_epochs, order="uniform",
                    max_samples=args.uniform_samples)  # fmt: skip
            result["rows"] = rows
            result["targets"] = targets(result)
            if LAYOUT_RECORD.is_file():  # copied into the result, which the document is rendered from alone
                result["layout_cold"] = json.loads(LAYOUT_RECORD.read_text())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(markdown(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))


def store_rate(s3, proxy: str, keys: list[str], threads: int = 4) -> dict:
    """What one request to the store costs here: ``keys`` (shard files) read one after the other, then by
    ``threads`` at once (as the prefetcher does), through the plain proxy (the epochs' first request to moto
    is not left to pay for a client's start)."""
    from concurrent.futures import ThreadPoolExecutor

    import boto3

    client = boto3.client("s3", endpoint_url=proxy)  # the dummy credentials of the environment (DUMMY_ENV)

    def get(key: str) -> None:
        client.get_object(Bucket=s3.bucket, Key=f"cache/{key}")["Body"].read()

    get(keys[0])
    t = time.perf_counter()
    for k in keys:
        get(k)
    serial = (time.perf_counter() - t) / len(keys)
    t = time.perf_counter()
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(get, keys))
    return {"requests": len(keys), "serial_ms": serial * 1e3, "threads": threads,
            "parallel_per_s": len(keys) / (time.perf_counter() - t)}  # fmt: skip


def store_lines(res: dict) -> list[str]:
    store = res.get("store")
    if not store:
        return []
    return [
        "",
        f"The store's own cost per request (moto through the plain proxy, {store['requests']} shard-file GETs "
        f"measured before the rows): {store['serial_ms']:.0f} ms one after the other, "
        f"{store['parallel_per_s']:.0f} requests/s {store['threads']} at a time (the prefetcher's threads), i.e. "
        f"~{res['parts'] / store['parallel_per_s']:.1f} s for {res['parts']} requests: an epoch's shard GETs alone "
        "take that long, whatever the order, on this 2-core machine where moto's CPU competes with the loader's "
        "workers.",
    ]


def warm_rate(res: dict) -> float | None:
    """Samples/s of the median warm local epoch, over both warm rows (every epoch but the one filling the cache):
    they read local files only, so the proxy does not matter, and one row's two epochs alone moved with the load
    (3.0 s against 5.1 s for the same epochs in one run)."""
    warm = [r for r in res["rows"] if r["name"].endswith("warm local")]
    rates = [e["samples"] / e["seconds"] for r in warm for e in r["epochs"][1:]]
    return float(np.median(rates)) if rates else None


def vs_warm(res: dict, name: str) -> list[float]:
    """Seconds per sample of each epoch of row ``name`` over the median warm local epoch's (:func:`warm_rate`)."""
    base = warm_rate(res)
    if base is None:
        return []
    return [base / (e["samples"] / e["seconds"]) for r in _rows(res, name) for e in r["epochs"]]


def targets(res: dict) -> list[dict]:
    """Issue 25's goals for the shard-aware rows, judged on the spread of their epochs."""
    from benchmarks import goals

    out = []
    g = goals.BUCKET_EPOCH
    for name in ("shard-aware", "delayed: shard-aware"):
        runs = _rows(res, name) + _rows(res, f"{name}, cold")
        fetched = [e["shard_bytes"] / res["epoch_bytes"] for r in runs for e in r["epochs"]]
        out.append({"issue": 25, "target": f"{name}: fetched ≤ {g['fetched']:g}× the shard bytes an epoch reads",
                    "value": goals.spread_text(goals.spread(fetched), "{:.2f}"),
                    "met": goals.judge(fetched, g["fetched"], at_least=False)})  # fmt: skip
        later = vs_warm(res, name)[1:]
        cold = cold_ratios(res, name)
        for what, ratios in (("the cold (first) epoch", cold), ("the later epochs", later)):
            if not ratios:
                continue
            out.append({"issue": 25, "target": f"{name}: {what} ≤ {g['vs_warm']:g}× a warm local epoch's time",
                        "value": goals.spread_text(goals.spread(ratios), "{:.2f}"),
                        "met": goals.judge(ratios, g["vs_warm"], at_least=False)})  # fmt: skip
    return out


def cold_ratios(res: dict, name: str) -> list[float]:
    """The first epoch of every run of ``name`` from an empty local cache (``name`` and its ``, cold`` runs) over
    the warm local epoch."""
    first = vs_warm(res, name)[:1]
    return first + vs_warm(res, f"{name}, cold")


def markdown(res: dict) -> str:
    total, bound = res["epoch_bytes"], res["bound"]
    lines = [
        f"{res['scenes']} shards ({res['parts']} shard files, {total / 1e6:.1f} MB an epoch reads), local cache "
        f"bound {bound / 1e6:.2f} MB (10 %), `ShardLoader` {res['workers']} workers, batch {res['batch_size']}; "
        f"moto on 127.0.0.1 through a counting proxy; `delayed`: +{res['latency_ms']:g} ms a request and one "
        f"{res['mbps']:g} MB/s link. Build and upload: {res['build_s']:.0f} s. `vs warm`: seconds per sample over "
        "the median warm local epoch's (the warm rows' first epoch fills the cache and is not counted); `fetched`: "
        "GET bytes of shard files over the shard bytes of the samples read; `GETs`: of shard files; `requests`: all "
        "the store was asked during the epoch (manifests, HEADs, …).",
        *store_lines(res),
        "",
        "| run | order (window) | epoch | samples | s | samples/s | vs warm | fetched | GETs | requests | files "
        "| blocks | +open |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    warm = warm_rate(res)
    summary = []
    for r in res["rows"]:
        ratios = []
        for k, e in enumerate(r["epochs"]):
            if r["name"].endswith("warm local") and k == 0:
                continue  # the filling epoch
            rate = e["samples"] / e["seconds"]
            vs = warm / rate if warm else float("nan")
            ratios.append(vs)
            read = total * e["samples"] / r["per_epoch"]
            window = f" ({r['window']})" if r["window"] else ""
            fits = r["bound"] > total
            lines.append(
                f"| {r['name']} | {r['order']}{window} | {k + 1} | {e['samples']} | {e['seconds']:.1f} | {rate:.0f} | "
                f"{vs:.2f}× | {e['shard_bytes'] / read:.2f}× | {e['shard_gets']} | {e['requests']} | "
                + (
                    "– | – | – |"
                    if fits
                    else f"{r['max_files'] / r['bound']:.2f} | {r['max_listed_disk'] / r['bound']:.2f} | "
                    f"{r['max_disk'] / r['bound']:.2f} |"
                )
            )
        summary.append(
            f"| {r['name']} | {len(ratios)} | {min(ratios):.2f}× | {float(np.median(ratios)):.2f}× | "
            f"{max(ratios):.2f}× |"
        )
    lines += ["", "| run | epochs | vs warm: min | median | max |", "|---|---:|---:|---:|---:|", *summary]
    return "\n".join([*lines, *cpu_lines(res), "", *projection(res), *layout_lines(res.get("layout_cold"))])


def cpu_lines(res: dict) -> list[str]:
    """Where an epoch's time goes: CPU seconds of each process (this one: the loader's dispatch, the prefetch
    threads, the cache sampler; the workers; moto; the proxy) against the two cores' wall seconds."""
    rows = [r for r in res["rows"] if r["epochs"] and r["epochs"][0].get("cpu")]
    if not rows:
        return []
    names = ("main", "workers", "moto", "proxy")
    lines = ["", "CPU seconds an epoch (median over the row's epochs; the warm rows without their filling epoch), and "
             "all of it over 2 cores × the epoch's seconds:", "",
             "| run | s | " + " | ".join(names) + " | CPU ÷ (2 × s) |",
             "|---|---:|" + "---:|" * (len(names) + 1)]  # fmt: skip
    for r in rows:
        eps = r["epochs"][1:] if r["name"].endswith("warm local") else r["epochs"]
        sec = float(np.median([e["seconds"] for e in eps]))
        cpu = {n: float(np.median([e["cpu"].get(n, 0.0) for e in eps])) for n in names}
        busy = float(np.median([sum(e["cpu"].values()) / (2 * e["seconds"]) for e in eps]))
        lines.append(f"| {r['name']} | {sec:.1f} | " + " | ".join(f"{cpu[n]:.1f}" for n in names) + f" | {busy:.2f} |")
    return lines


LAYOUT_ROWS = ("warm local", "shard-aware", "delayed: warm local", "delayed: shard-aware")


def layout_entry(saved: dict, label: str) -> dict:
    """One entry of :data:`LAYOUT_RECORD` from a saved ``benchmarks/results/bucket_epoch.json`` (its provenance and
    the epochs of the rows the cold-epoch ratio is computed from, as :func:`vs_warm` computes it)."""
    p, data = saved["provenance"], saved["data"]
    keep = ("run_id", "date", "commit", "dirty", "quick", "loadavg_start", "loadavg_end")
    rows = [{"name": r["name"], "epochs": [{"seconds": e["seconds"], "samples": e["samples"]} for e in r["epochs"]]}
            for r in data["rows"] if r["name"] in LAYOUT_ROWS]  # fmt: skip
    return {"label": label, "provenance": {k: p.get(k) for k in keep}, "epoch_bytes": data["epoch_bytes"],
            "scenes": data["scenes"], "rows": rows}  # fmt: skip


def layout_lines(record: dict | None) -> list[str]:
    """Issue 24's table: the shard-aware cold (first) epoch over the warm local epoch, before and after the
    compact cache, each from its own saved run (later epochs beside it)."""
    if not record:
        return []
    lines = [
        "",
        f"**Issue 24: the cold epoch from the bucket, before and after the compact cache.** {record['what']}",
        "",
        "| layout | run (commit, load) | MB an epoch reads | cold epoch vs warm | later epochs | delayed: cold "
        "| later |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for entry in record["entries"]:
        p = entry["provenance"]
        cells = []
        for name in ("shard-aware", "delayed: shard-aware"):
            ratios = vs_warm(entry, name)
            later = f"{min(ratios[1:]):.2f}–{max(ratios[1:]):.2f}×" if len(ratios) > 1 else "–"
            cells += [f"{ratios[0]:.2f}×" if ratios else "–", later]
        load = f"{p['loadavg_start'][0]:.1f} → {p['loadavg_end'][0]:.1f}"
        lines.append(f"| {entry['label']} | {p['date']}, {p['commit']}, load {load} | "
                     f"{entry['epoch_bytes'] / 1e6:.2f} | " + " | ".join(cells) + " |")  # fmt: skip
    return lines


# train_full (issue 25's figures: BENCHMARKS.md's scale and build sections): shards, samples a shard, bytes a sample
# reads today and after the cache-size issue, the default local bound and what it keeps besides shards
TRAIN_FULL = {"shards": 16_800, "per_shard": 2_048, "sample_bytes": 24e3, "compact_sample_bytes": 18e3,
              "bound": 32 * 2**30, "kept": 3e9}  # fmt: skip
LINKS_GBPS = (1, 10, 25)


def _rows(res: dict, name: str) -> list[dict]:
    return [r for r in res["rows"] if r["name"] == name]


def projection(res: dict) -> list[str]:
    """train_full from a bucket at a few link speeds, from this run's measured ratios (fetched bytes of the
    shard-aware order, refetches per sample of the uniform one) and shard_window's rule for the window."""
    shard_aware = [e for r in _rows(res, "shard-aware") + _rows(res, "delayed: shard-aware") for e in r["epochs"]]
    if not shard_aware:
        return []
    fetched = max(e["shard_bytes"] for e in shard_aware) / res["epoch_bytes"]  # the worst epoch
    tf = TRAIN_FULL
    shard = tf["per_shard"] * tf["sample_bytes"]
    extra = -(-4 // 2) + 1  # PrefetchSampler's 4 files ahead (two shards) and one download (shard_window)
    window = (int((tf["bound"] - tf["kept"]) // shard) - extra) // 2
    uniform = [e for r in _rows(res, "uniform") + _rows(res, "delayed: uniform") for e in r["epochs"]]
    files_per_shard = res["parts"] / res["scenes"]  # a sample reads two files of its shard
    miss = 1 - tf["bound"] / (tf["shards"] * shard)  # a uniform sample's shard is local with this chance only
    lines = [
        f"**Projection for train_full on a bucket** ({tf['shards']:,} shards of ~{tf['per_shard']:,} samples, "
        f"~{tf['sample_bytes'] / 1e3:.0f} kB read a sample (~{shard / 1e6:.0f} MB a shard, "
        f"~{tf['shards'] * shard / 1e9:.0f} GB an epoch; ~{tf['compact_sample_bytes'] / 1e3:.0f} kB after the "
        f"cache-size issue), the default {tf['bound'] / 2**30:.0f} GiB local bound, ~{tf['kept'] / 1e9:.0f} GB of it "
        f"indices and map rasters): `shard_window` gives K = {window} shards (two blocks of "
        f"~{window * shard / 1e9:.0f} GB beside 4 prefetched files and one download), a block of "
        f"~{window * tf['per_shard'] / 1e3:.0f} k samples. The shard-aware order fetched at most {fetched:.2f}× the "
        "shard bytes an epoch reads in this run, so a sample costs that much transfer; the uniform order's sample "
        f"lands in a shard that is not local with probability ~{miss:.2f} and fetches the whole shard.",
    ]
    if uniform:
        gets = sum(e["shard_gets"] for e in uniform) / files_per_shard
        samples = sum(e["samples"] for e in uniform)
        expect = 1 - res["bound"] / res["epoch_bytes"]
        lines[-1] += (
            f" (Measured here: the uniform order fetched {gets / samples:.2f} shards a sample read against "
            f"{expect:.2f} by that rule for a 10 % bound: more, as a file evicted before its last read is fetched "
            "again, so the uniform column below is an upper bound.)"
        )
    lines += ["", "| link | shard-aware: samples/s the link carries | compact (18 kB) | uniform |",
              "|---|---:|---:|---:|"]  # fmt: skip
    for gbps in LINKS_GBPS:
        rate = gbps * 1e9 / 8
        lines.append(
            f"| {gbps} Gb/s | {rate / (tf['sample_bytes'] * fetched):,.0f} | "
            f"{rate / (tf['compact_sample_bytes'] * fetched):,.0f} | {rate / (shard * miss):.1f} |"
        )
    lines += [
        "",
        "Above ~1 Gb/s the shard-aware epoch is bound by the loader's decode and the GPU (a GPU reads ~1,000 "
        "samples/s), not by the store; the uniform shuffle is bound by the link at a few samples a second. "
        "Latency: 4 files ahead are two shards, ~4,100 samples (~4 s of a GPU's reading), against ~0.2 s to fetch "
        "a 50 MB shard on one of 4 threads sharing 10 Gb/s, plus a request's round trip: hidden.",
    ]
    return lines


if __name__ == "__main__":
    main()
