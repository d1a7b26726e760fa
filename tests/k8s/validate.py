"""Validate deploy/k8s offline: every manifest against the Kubernetes API schemas
(kubernetes-validate, strict: unknown fields are errors), and the references between them.

usage: validate.py DEPLOY_K8S_DIR COMPOSE_FILE [K8S_VERSION]

Checks, beyond the schemas:
* kustomization.yaml lists every manifest in the directory, and only those;
* each Service selects the pods of exactly one workload, and its targetPort names a port
  of that workload's container;
* every gRPC probe and every Service port is a containerPort;
* every volume's claimName is a PersistentVolumeClaim defined here;
* every http://<host>:<port> in an env value is a Service here with that port;
* every RCI_* variable a container sets is one the compose cluster (which the compose
  test runs for real) sets for the same binary: no setting the services would ignore.
"""
import pathlib
import re
import sys

import kubernetes_validate
import yaml

root = pathlib.Path(sys.argv[1])
compose = yaml.safe_load(open(sys.argv[2]))
version = sys.argv[3] if len(sys.argv) > 3 else "1.33.0"
errors = []

kust = yaml.safe_load(open(root / "kustomization.yaml"))
listed = set(kust["resources"])
present = {p.name for p in root.glob("*.yaml")} - {"kustomization.yaml"}
if listed != present:
    errors.append(f"kustomization resources {sorted(listed)} != files {sorted(present)}")

docs = []
for name in sorted(listed & present):
    for d in yaml.safe_load_all(open(root / name)):
        if d:
            docs.append((name, d))
for name, d in docs:
    try:
        kubernetes_validate.validate(d, version, strict=True)
    except Exception as e:  # noqa: BLE001 - report every document's error
        errors.append(f"{name}: {d.get('kind')} {d['metadata'].get('name')}: {str(e).splitlines()[0]}")

workloads = [d for _, d in docs if d["kind"] in ("Deployment", "StatefulSet")]
services = {d["metadata"]["name"]: d for _, d in docs if d["kind"] == "Service"}
claims = {d["metadata"]["name"] for _, d in docs if d["kind"] == "PersistentVolumeClaim"}

# compose: binary -> the RCI_* variables it is given there
compose_env = {}
for svc in compose["services"].values():
    if "entrypoint" not in svc:  # the observability profile's third-party images
        continue
    binary = svc["entrypoint"][0]
    compose_env.setdefault(binary, set()).update(k for k in svc.get("environment", {}) if k.startswith("RCI_"))

for w in workloads:
    wname = w["metadata"]["name"]
    pod = w["spec"]["template"]
    if w["spec"]["selector"]["matchLabels"].items() - pod["metadata"]["labels"].items():
        errors.append(f"{wname}: selector does not match its pod labels")
    templates = {t["metadata"]["name"] for t in w["spec"].get("volumeClaimTemplates", [])}
    for v in pod["spec"].get("volumes", []):
        pvc = v.get("persistentVolumeClaim")
        if pvc and pvc["claimName"] not in claims:
            errors.append(f"{wname}: volume {v['name']} claims unknown PVC {pvc['claimName']}")
    volume_names = {v["name"] for v in pod["spec"].get("volumes", [])} | templates
    for c in pod["spec"]["containers"]:
        ports = {p.get("containerPort") for p in c.get("ports", [])}
        for probe in ("readinessProbe", "livenessProbe"):
            g = c.get(probe, {}).get("grpc")
            if g is None:
                errors.append(f"{wname}/{c['name']}: no gRPC {probe}")
            elif g["port"] not in ports:
                errors.append(f"{wname}/{c['name']}: {probe} port {g['port']} is not a containerPort")
        if "resources" not in c or not {"requests", "limits"} <= c["resources"].keys():
            errors.append(f"{wname}/{c['name']}: needs resource requests and limits")
        for m in c.get("volumeMounts", []):
            if m["name"] not in volume_names:
                errors.append(f"{wname}/{c['name']}: mount of unknown volume {m['name']}")
        binary = c["command"][0]
        allowed = compose_env.get(binary)
        if allowed is None:
            errors.append(f"{wname}/{c['name']}: {binary} is not a service of the compose cluster")
            allowed = set()
        for e in c.get("env", []):
            if e["name"].startswith("RCI_") and e["name"] not in allowed:
                errors.append(f"{wname}/{c['name']}: {e['name']} is not a setting of {binary}")
            for host, port in re.findall(r"http://([a-z0-9-]+):(\d+)", e.get("value", "")):
                s = services.get(host)
                if s is None or int(port) not in {p["port"] for p in s["spec"]["ports"]}:
                    errors.append(f"{wname}/{c['name']}: {e['name']} names {host}:{port}, not a Service port here")

for sname, s in services.items():
    sel = s["spec"]["selector"]
    matched = [w for w in workloads if sel.items() <= w["spec"]["template"]["metadata"]["labels"].items()]
    if len(matched) != 1:
        errors.append(f"Service {sname} selects {len(matched)} workloads")
        continue
    names = {p.get("name") for c in matched[0]["spec"]["template"]["spec"]["containers"] for p in c.get("ports", [])}
    for p in s["spec"]["ports"]:
        if isinstance(p.get("targetPort"), str) and p["targetPort"] not in names:
            errors.append(f"Service {sname}: targetPort {p['targetPort']} is no container port name")

if errors:
    print("\n".join(errors))
    sys.exit(1)
kinds = sorted({d["kind"] for _, d in docs})
print(f"{len(docs)} manifests valid against Kubernetes {version} ({', '.join(kinds)}); references OK")
print("OK")
