#!/usr/bin/env python3
"""The shipped Grafana dashboards against a real Prometheus and the services' real logs.

Brings up the compose cluster (image rci:local, every /metrics published on 127.0.0.1),
starts Debian's Prometheus scraping those ports, runs one job that generates, labels (RCI)
and trains, then:

* evaluates every PromQL expression of rci-metrics.json through Prometheus's HTTP API: each
  must parse and return at least one series;
* checks that every field the LogQL queries of rci-logs.json read (stream labels, `| json`
  fields in filters, `line_format` and `by (...)`) exists in the services' JSON log lines,
  flattened as Loki's json parser flattens them (`fields.message` -> `fields_message`).

`make dashboards-check` (it installs Debian's prometheus when missing and builds the image
first). Exit 1 on any failure. Loopback only; the compose project is removed at the end.
"""

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
DASH = os.path.join(ROOT, "deploy", "observability", "grafana", "dashboards")
SERVICES = ["coordinator", "redistributor", "learner", "actor-1", "actor-2"]
METRIC_VARS = {
    "coordinator": "RCI_METRICS_PORT_COORDINATOR",
    "redistributor": "RCI_METRICS_PORT_REDISTRIBUTOR",
    "learner": "RCI_METRICS_PORT_LEARNER",
    "actor-1": "RCI_METRICS_PORT_ACTOR_1",
    "actor-2": "RCI_METRICS_PORT_ACTOR_2",
}


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def exprs(path):
    """Every `expr` in a dashboard, in order."""
    out = []

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                if k == "expr" and isinstance(v, str):
                    out.append(v)
                else:
                    walk(v)
        elif isinstance(o, list):
            for x in o:
                walk(x)

    with open(path) as f:
        walk(json.load(f))
    return out


def rci_binary():
    """`RCI_BIN`, else the dev build `make dashboards-check` makes, else a release build."""
    if os.environ.get("RCI_BIN"):
        return os.environ["RCI_BIN"]
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    for profile in ("debug", "release"):
        p = os.path.join(target, profile, "rci")
        if os.path.exists(p):
            return p
    sys.exit("no rci binary: build it first (cargo build -p rci)")


def get(url, timeout=10):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


def promql(prom, expr):
    url = f"http://127.0.0.1:{prom}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    try:
        return get(url)
    except urllib.error.HTTPError as e:  # a parse error answers 400 with a JSON body
        return json.loads(e.read())


def flatten(obj, prefix=""):
    """Loki's json parser: nested keys joined with `_`."""
    out = {}
    for k, v in obj.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "_"))
        else:
            out[key] = v
    return out


def logql_parts(q):
    """(stream selector labels, {field: value} equality filters, fields read)."""
    m = re.search(r"(?<!\{)\{(\w[^{}]*)\}(?!\})", q)  # the stream selector, not a {{.field}}
    selector = m.group(1)
    labels = {m.group(1): (m.group(2), m.group(3))
              for m in re.finditer(r'(\w+)\s*(=~|=)\s*"([^"]*)"', selector)}
    rest = q[m.end():]
    equal = {}
    read = set()
    for m in re.finditer(r'\|\s*(\w+)\s*(=~|=|!=)\s*"([^"]*)"', rest):
        read.add(m.group(1))
        if m.group(2) == "=":
            equal[m.group(1)] = m.group(3)
    read.update(re.findall(r"\{\{\s*\.(\w+)\s*\}\}", rest))
    for m in re.finditer(r"by\s*\(([^)]*)\)", q):
        read.update(x.strip() for x in m.group(1).split(",") if x.strip())
    return labels, equal, read


def main():
    if shutil.which("prometheus") is None:
        sys.exit("no prometheus on PATH: apt-get install prometheus (make dashboards-check does)")
    image = os.environ.get("RCI_IMAGE", "rci:local")
    if subprocess.run(["docker", "image", "inspect", image], capture_output=True).returncode:
        sys.exit(f"image {image} is missing: bash deploy/build-image.sh")
    rci = rci_binary()
    project = f"rcidash{os.getpid()}"
    ports = {"RCI_PORT": free_port(), "RCI_POLICY_PORT": free_port()}
    metrics = {s: free_port() for s in SERVICES}
    for s, var in METRIC_VARS.items():
        ports[var] = metrics[s]
    env = dict(os.environ, **{k: str(v) for k, v in ports.items()})
    compose = ["docker-compose", "-p", project, "-f", "docker-compose.yml"]
    deploy = os.path.join(ROOT, "deploy")
    work = tempfile.mkdtemp(prefix="rci-dash-")
    prom = free_port()
    failures = []
    proc = None
    try:
        up = subprocess.run(compose + ["up", "-d"], cwd=deploy, env=env, capture_output=True, text=True)
        if up.returncode:
            sys.exit(f"compose up: {up.stderr}")
        config = os.path.join(work, "prometheus.yml")
        with open(config, "w") as f:
            f.write("global:\n  scrape_interval: 2s\nscrape_configs:\n  - job_name: rci\n    static_configs:\n")
            for s in SERVICES:
                f.write(f"      - targets: ['127.0.0.1:{metrics[s]}']\n        labels: {{compose_service: {s}}}\n")
        proc = subprocess.Popen(
            ["prometheus", f"--config.file={config}", f"--storage.tsdb.path={work}/tsdb",
             f"--web.listen-address=127.0.0.1:{prom}"],
            stdout=subprocess.DEVNULL, stderr=open(os.path.join(work, "prometheus.log"), "w"))
        addr = f"http://127.0.0.1:{ports['RCI_PORT']}"
        deadline = time.time() + 180
        while subprocess.run([rci, "health", "--addr", addr], capture_output=True).returncode:
            if time.time() > deadline:
                sys.exit("the coordinator never became healthy")
            time.sleep(1)
        t0 = time.time()
        job = subprocess.run(
            [rci, "--log", "warn", "job", "--addr", addr, "submit", "--env", "reach",
             "--episodes", "512", "--shard-episodes", "64", "--method", "rci",
             "--cost-config", '{"decomp": {"hidden": 16, "epochs": 3}}',
             "--train-budget-percentile", "30", "--train-updates", "200", "--eval-episodes", "10",
             "--watch"],
            capture_output=True, text=True, timeout=900)
        print(f"job: exit {job.returncode} in {time.time() - t0:.0f} s; {job.stdout.strip().splitlines()[-1:] or ''}")
        if job.returncode:
            failures.append(f"the job failed: {job.stderr[-500:]}")
        time.sleep(15)  # a few scrapes after the job, so rates over the job are defined
        targets = get(f"http://127.0.0.1:{prom}/api/v1/targets")["data"]["activeTargets"]
        down = [t["scrapeUrl"] for t in targets if t["health"] != "up"]
        print(f"prometheus: {len(targets)} targets, {len(targets) - len(down)} up")
        if down:
            failures.append(f"targets not up: {down}")

        print("\nPromQL (rci-metrics.json): series returned")
        for e in exprs(os.path.join(DASH, "rci-metrics.json")):
            r = promql(prom, e)
            n = len(r.get("data", {}).get("result", [])) if r.get("status") == "success" else -1
            print(f"  {n:>3}  {e}")
            if r.get("status") != "success":
                failures.append(f"does not parse: {e}: {r.get('error')}")
            elif n < 1:
                failures.append(f"no series: {e}")

        lines = {}
        for s in SERVICES:
            out = subprocess.run(["docker", "logs", f"{project}_{s}_1"], capture_output=True, text=True)
            parsed = []
            for line in (out.stdout + out.stderr).splitlines():
                try:
                    o = json.loads(line)
                except ValueError:
                    continue
                if isinstance(o, dict):
                    parsed.append(flatten(o))
            lines[s] = parsed  # promtail labels a line with its compose service
        print(f"\nLogQL (rci-logs.json): {sum(len(v) for v in lines.values())} JSON lines read")
        for q in exprs(os.path.join(DASH, "rci-logs.json")):
            labels, equal, read = logql_parts(q)
            if "service" not in labels:
                failures.append(f"no service selector: {q}")
                continue
            op, value = labels["service"]
            picked = [s for s in SERVICES
                      if (re.fullmatch(value, s) if op == "=~" else s == value)]
            if not picked:
                failures.append(f"the selector matches no service: {q}")
            pool = [l for s in picked for l in lines[s]]
            matching = [l for l in pool if all(str(l.get(k)) == v for k, v in equal.items())]
            missing = []
            for field in sorted(read):
                if field == "service":
                    continue  # a stream label (promtail's relabel), not a log field
                where = matching if matching else pool
                if not any(field in l for l in where):
                    missing.append(field)
            state = f"{len(matching)} matching lines" if equal else f"{len(pool)} lines"
            print(f"  {state:>22}  fields {sorted(read)}  {'ok' if not missing else 'MISSING ' + str(missing)}")
            if missing:
                failures.append(f"fields {missing} absent from the logs: {q}")
    finally:
        if proc:
            proc.terminate()
            proc.wait(10)
        subprocess.run(compose + ["down", "-v", "--timeout", "5"], cwd=deploy, env=env, capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    if failures:
        print("\nFAILED:\n  " + "\n  ".join(failures))
        sys.exit(1)
    print("\ndashboards-check: every PromQL expression returns series from a real Prometheus, "
          "every LogQL field is in the logs")


if __name__ == "__main__":
    main()
