"""`make image-test`: the Dockerfile built for real without a Docker engine, and its image run.

    python deploy/image_test.py [--bundle bundles/default] [--keep]

1. A stand-in for ``python:3.11-slim``, built once and kept in buildah's image store
   (image registries are out of reach here): a Debian bookworm root file system made with
   ``debootstrap`` (bookworm's Python is 3.11), with ``python`` and ``pip`` on PATH as in
   the official image.
2. The Dockerfile, unchanged, built by ``buildah bud`` from that base. This machine's
   package access (pip's index, extra indexes, find-links, CA bundle, read from pip's own
   configuration) goes in as build arguments and read-only bind mounts of the RUN steps:
   nothing of it lands in the image, and the check below proves it.
3. The runtime image's own CMD run with its ENV, USER and WORKDIR (``buildah run``, host
   network; LLGD_HOST and LLGD_PORT overridden to 127.0.0.1 and a free port), and checked:
   uid 10001; no torch, model/ or export/; the HEALTHCHECK command passes while it serves
   and fails once it is gone; /readyz turns 200; /grasp answers as the local bundle does for
   the same seed; SIGTERM ends it within the drain and grace periods, exit status 0.
   It prints the build's time and the image's real size.

Exits 1 with one line where buildah cannot run (not installed, or no permission: it needs
root, as it has in CI and on the project's machines). `make docker` stays the command where
a Docker engine runs.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASE = "localhost/llgd-standin/python:3.11-slim"  # the stand-in base, kept in buildah's store
IMAGE = "localhost/llgd:image-test"
# What the official python:3.11-slim has that the checks and the Dockerfile use: Python 3.11
# with pip, the CA certificates, useradd (passwd, in every Debian base).
PACKAGES = ["python3", "python3-pip", "ca-certificates"]
MIRROR = os.environ.get("DEBIAN_MIRROR", "http://deb.debian.org/debian")
# Where a host file or folder that pip needs is mounted in a RUN step. buildah leaves the
# mount points behind, empty (as BuildKit may for RUN --mount targets): the check below
# proves that nothing of their content stays.
MOUNTS = "/run/llgd-host"


class Failed(Exception):
    """A step or a check that did not hold: one line of why."""


def log(message: str) -> None:
    print(f"image-test: {message}", flush=True)


def run(argv: list[str], timeout: float = 600, check: bool = True, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, **kw)
    if check and proc.returncode != 0:
        raise Failed(f"{shlex.join(argv[:4])} ... exited {proc.returncode}: {(proc.stderr or proc.stdout).strip()[-2000:]}")
    return proc


# --- buildah, and the stand-in base -----------------------------------------------------------


def buildah_usable() -> None:
    if shutil.which("buildah") is None:
        raise Failed("buildah is not installed: `apt-get install buildah debootstrap` (as root; make image-test does it as root)")
    probe = run(["buildah", "from", "--quiet", "scratch"], check=False, timeout=120)
    if probe.returncode != 0:
        raise Failed(f"buildah cannot run here (it needs root or a user namespace): {probe.stderr.strip()[-500:]}")
    run(["buildah", "rm", probe.stdout.strip()])


def image_exists(name: str) -> bool:
    return run(["buildah", "inspect", "--type", "image", name], check=False, timeout=60).returncode == 0


def build_base(work: Path) -> None:
    """debootstrap a bookworm root file system and commit it as BASE."""
    if shutil.which("debootstrap") is None:
        raise Failed("debootstrap is not installed: `apt-get install debootstrap` (as root; make image-test does it as root)")
    rootfs = work / "rootfs"
    log(f"building the stand-in base {BASE} from Debian bookworm ({MIRROR}), once")
    start = time.monotonic()
    run(["debootstrap", "--variant=minbase", "--include=" + ",".join(PACKAGES), "bookworm", str(rootfs), MIRROR],
        timeout=1800)
    # As the official image: `python` and `pip` on PATH, and pip free to install into the
    # system Python (the image is the environment; PEP 668's marker would refuse it).
    (rootfs / "usr/local/bin/python").symlink_to("/usr/bin/python3")
    (rootfs / "usr/local/bin/pip").symlink_to("/usr/bin/pip3")
    for marker in rootfs.glob("usr/lib/python3*/EXTERNALLY-MANAGED"):
        marker.unlink()
    # Nothing the official slim image keeps either: downloaded packages, package lists, docs.
    for junk in ("var/cache/apt/archives", "var/lib/apt/lists", "usr/share/doc", "usr/share/man", "usr/share/locale"):
        for child in (rootfs / junk).glob("*"):
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            elif child.name not in ("lock", "partial"):
                child.unlink()
    tar = work / "rootfs.tar"
    run(["tar", "-C", str(rootfs), "--numeric-owner", "-cf", str(tar), "."], timeout=600)
    ctr = run(["buildah", "from", "--quiet", "scratch"]).stdout.strip()
    try:
        run(["buildah", "add", "--quiet", ctr, str(tar), "/"], timeout=600)
        run(["buildah", "config", "--env", "PATH=/usr/local/bin:/usr/local/sbin:/usr/bin:/usr/sbin:/bin:/sbin",
             "--env", "LANG=C.UTF-8", "--cmd", "python3", "--label",
             "org.opencontainers.image.description=stand-in for python:3.11-slim (Debian bookworm, make image-test)", ctr])
        run(["buildah", "commit", "--quiet", "--rm", ctr, BASE], timeout=600)
    except BaseException:
        run(["buildah", "rm", ctr], check=False)
        raise
    log(f"base built in {time.monotonic() - start:.0f} s")


# --- this machine's package access --------------------------------------------------------


def pip_settings() -> dict[str, str]:
    """pip's effective index-url, extra-index-url, find-links and cert here: its config files
    and PIP_* variables, as `pip config list` reports them (the environment wins)."""
    out = run([sys.executable, "-m", "pip", "config", "list"], timeout=120).stdout
    found: dict[str, tuple[int, str]] = {}
    rank = {"global": 0, "install": 1, ":env:": 2}
    for line in out.splitlines():
        key, _, value = line.partition("=")
        scope, _, name = key.rpartition(".")
        if name in ("index-url", "extra-index-url", "find-links", "cert"):
            value = value.strip().strip("'\"")
            level = rank.get(scope, 0)
            if name not in found or level >= found[name][0]:
                found[name] = (level, value)
    return {name: value for name, (_, value) in found.items()}


def build_access(settings: dict[str, str]) -> tuple[list[str], list[str]]:
    """(build arguments, bind mounts) that give a RUN step the packages pip finds here.
    Local paths (file:// indexes, find-links folders, the CA bundle) are mounted read-only
    under MOUNTS, and the arguments name them there."""
    mounts: dict[str, str] = {}

    def inside(path: str) -> str:
        host = str(Path(path).resolve())
        if not Path(host).exists():
            raise Failed(f"pip's configuration names {path}, which does not exist")
        mounts.setdefault(host, f"{MOUNTS}/{len(mounts)}-{Path(host).name}")
        return mounts[host]

    def location(value: str) -> str:
        if value.startswith("file://"):  # a local index: its pages link to files beside it (../../files/...)
            path = Path(value[len("file://"):].rstrip("/"))
            return "file://" + inside(str(path.parent)) + "/" + path.name
        if value.startswith("/"):
            return inside(value)
        return value  # a URL: reached over the network as it is here

    args = []
    index = settings.get("index-url", "https://pypi.org/simple")
    args += ["PIP_INDEX_URL=" + location(index)]
    # The host's torch comes the way it comes here (Makefile's TORCH_PIN: pip's own sources,
    # the CPU wheel among its find-links), not from PyTorch's index, which is out of reach.
    args += ["TORCH_INDEX_URL=" + location(index)]
    if settings.get("extra-index-url"):
        args += ["PIP_EXTRA_INDEX_URL=" + " ".join(location(v) for v in settings["extra-index-url"].split())]
    if settings.get("find-links"):
        args += ["PIP_FIND_LINKS=" + " ".join(location(v) for v in settings["find-links"].split())]
    if settings.get("cert"):
        args += ["PIP_CERT=" + inside(settings["cert"])]
    return args, [f"{host}:{target}:ro" for host, target in mounts.items()]


# --- the build ---------------------------------------------------------------------------


def build_image(args: list[str], mounts: list[str], build_log: Path) -> float:
    argv = ["buildah", "bud", "--isolation", "chroot", "--network", "host", "--layers", "--format", "docker", "--pull=never",
            "--file", str(ROOT / "Dockerfile"), "--tag", IMAGE, "--build-arg", f"BASE_IMAGE={BASE}"]
    for arg in args:
        argv += ["--build-arg", arg]
    for mount in mounts:
        argv += ["--volume", mount]
    log("buildah bud " + " ".join(shlex.quote(a) for a in argv[2:]) + " .")
    start = time.monotonic()
    with open(build_log, "w") as out:
        proc = subprocess.run([*argv, str(ROOT)], stdout=out, stderr=subprocess.STDOUT, timeout=3600)
    seconds = time.monotonic() - start
    if proc.returncode != 0:
        tail = build_log.read_text()[-3000:]
        raise Failed(f"the build failed after {seconds:.0f} s (whole log: {build_log}):\n{tail}")
    return seconds


def image_config(name: str) -> dict:
    info = json.loads(run(["buildah", "inspect", "--type", "image", name]).stdout)
    return info["Docker"]["config"]  # the docker format: the only one that keeps HEALTHCHECK


def image_size(name: str) -> str:
    """buildah's own figure: the uncompressed layers in its store (as `docker images`)."""
    listed = json.loads(run(["buildah", "images", "--json", name]).stdout)
    return str(listed[0]["size"])


def tree_bytes(path: Path) -> int:
    """The bytes of the files under ``path`` (each hard link once), as `du -sb` counts them."""
    return int(run(["du", "-sb", str(path)], timeout=600).stdout.split()[0])


# --- running the image ----------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(entry.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def find_service(root: int, cmd: list[str]) -> int | None:
    """The pid under ``root`` (buildah run) whose command line is the image's CMD: what
    Docker would run as the container's PID 1."""
    todo = [root]
    while todo:
        pid = todo.pop()
        try:
            argv = (Path(f"/proc/{pid}/cmdline").read_bytes().rstrip(b"\0").split(b"\0"))
        except OSError:
            continue
        words = [a.decode() for a in argv]
        # buildah runs the CMD with its program resolved on the image's PATH
        if words[1:] == cmd[1:] and Path(words[0]).name == cmd[0]:
            return pid
        todo += children(pid)
    return None


def uids(pid: int) -> list[int]:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("Uid:"):
            return [int(v) for v in line.split()[1:]]
    raise Failed(f"no Uid line for pid {pid}")


def http(url: str, body: bytes | None = None, headers: dict | None = None, timeout: float = 60) -> tuple[int, bytes]:
    request = urllib.request.Request(url, data=body, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def multipart(fields: dict[str, str], image: bytes) -> tuple[bytes, dict[str, str]]:
    boundary = "llgd-image-test"
    parts = [f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="scene.png"\r\n'
             f"Content-Type: image/png\r\n\r\n".encode() + image + b"\r\n"]
    for name, value in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode())
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), {"Content-Type": f"multipart/form-data; boundary={boundary}"}


def scene_png() -> tuple[bytes, str]:
    """The README's scene (test_unseen, seed 30, sample 12) and its prompt."""
    import cv2

    from model.data.synthetic import SyntheticDataset

    sample = SyntheticDataset("test_unseen", 30)[12]
    ok, png = cv2.imencode(".png", cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR))
    assert ok
    return png.tobytes(), "grasp the purple ball please"


def local_answer(bundle: Path, body: bytes, headers: dict[str, str]) -> dict:
    """The same request answered by the checkout's service on the local bundle, in process."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    with TestClient(create_app(Settings(bundle_dir=bundle))) as client:
        deadline = time.monotonic() + 180  # the app loads its bundle after start-up, as in the image
        while client.get("/readyz").status_code != 200:
            if time.monotonic() > deadline:
                raise Failed(f"the local bundle {bundle} was not ready after 180 s")
            time.sleep(0.2)
        r = client.post("/grasp", content=body, headers=headers)
        if r.status_code != 200:
            raise Failed(f"the local bundle {bundle} answered {r.status_code}: {r.text[:500]}")
        return r.json()


def local_bundle(bundle: Path, version: str) -> Path:
    """The local bundle the image's should equal: ``bundle``, or the one of its precision
    siblings (``-float32``, ``-int8``, where `make bundle` keeps them) that has the version
    the image serves."""
    for candidate in (bundle, bundle.with_name(bundle.name + "-float32"), bundle.with_name(bundle.name + "-int8")):
        manifest = candidate / "manifest.json"
        if manifest.is_file() and json.loads(manifest.read_text())["version"] == version:
            return candidate
    raise Failed(f"no local bundle at {bundle} (or its -float32/-int8 siblings) serves version {version}: run `make bundle`")


class Checks:
    def __init__(self) -> None:
        self.failed: list[str] = []

    def __call__(self, name: str, ok: bool, detail: str = "") -> None:
        log(f"{'PASS' if ok else 'FAIL'}  {name}" + (f"  ({detail})" if detail else ""))
        if not ok:
            self.failed.append(name)


def check_image(args: argparse.Namespace, check: Checks, build_args: list[str], mounts: list[str]) -> None:
    config = image_config(IMAGE)
    env = dict(v.split("=", 1) for v in config.get("Env") or [])
    cmd, user, workdir = config["Cmd"], config["User"], config["WorkingDir"]
    log(f"the image's CMD {cmd}, USER {user}, WORKDIR {workdir}")
    healthcheck = (config.get("Healthcheck") or {}).get("Test") or []
    check("the image keeps its HEALTHCHECK", healthcheck[:1] == ["CMD"], str(healthcheck)[:80])

    ctr = run(["buildah", "from", "--quiet", "--pull=never", IMAGE]).stdout.strip()
    try:
        mount = Path(run(["buildah", "mount", ctr]).stdout.strip())
        try:
            app = tree_bytes(mount / "app")
            log(f"its files: {tree_bytes(mount) / 1e6:.0f} MB (du -sb), /app {app / 1e6:.0f} MB "
                f"(bundle {tree_bytes(mount / 'app/bundles/default') / 1e6:.0f} MB), "
                f"site-packages {sum(tree_bytes(p) for p in mount.glob('usr/local/lib/python3*/dist-packages')) / 1e6:.0f} MB")
            files_check(check, mount, env, build_args, mounts)
        finally:
            run(["buildah", "umount", ctr], check=False)
        serve_check(args, check, ctr, env, cmd, user, workdir, healthcheck[1:])
    finally:
        if not args.keep:
            run(["buildah", "rm", ctr], check=False)


def files_check(check: Checks, mount: Path, env: dict, build_args: list[str], mounts: list[str]) -> None:
    sites = [p for p in mount.glob("usr/local/lib/python3*/*-packages")] + [p for p in mount.glob("usr/lib/python3/dist-packages")]
    torch = [str(p.relative_to(mount)) for site in sites for p in site.glob("torch*")]
    check("no torch in the image", not torch, ", ".join(torch) or "no torch* in site-packages")
    app = mount / "app"
    check("no model/ or export/ in /app, but core/, service/ and the bundle",
          not (app / "model").exists() and not (app / "export").exists()
          and (app / "core").is_dir() and (app / "service").is_dir() and (app / "bundles/default/manifest.json").is_file(),
          " ".join(sorted(p.name for p in app.iterdir())))
    names = {a.split("=", 1)[0] for a in build_args}
    leaked = sorted(names & set(env))
    points = mount / MOUNTS.lstrip("/")
    kept = [str(p.relative_to(mount)) for p in points.rglob("*") if p.is_file() and p.stat().st_size] if points.exists() else []
    within = sorted(str(p.relative_to(points)) for p in points.iterdir()) if points.exists() else []
    check("no package source of the build in the image: not in ENV, nothing in the mount points",
          not leaked and not kept and all(len(Path(w).parts) == 1 for w in within),
          f"ENV {leaked or 'has none of ' + ', '.join(sorted(names))}; {MOUNTS}: "
          + (f"{len(within)} empty mount points" if within and not kept else f"files {kept}" if kept else "absent"))


def serve_check(args, check: Checks, ctr: str, env: dict, cmd: list[str], user: str, workdir: str, health: list[str]) -> None:
    port = free_port()
    override = {"LLGD_HOST": "127.0.0.1", "LLGD_PORT": str(port)}  # on this machine: loopback only, a free port
    env_args = [a for k, v in override.items() for a in ("--env", f"{k}={v}")]
    base = ["buildah", "run", "--isolation", "chroot", "--network", "host", "--user", user, "--workingdir", workdir]
    service_log = Path(args.work) / "service.log"
    out = open(service_log, "w")
    proc = subprocess.Popen([*base, *env_args, ctr, "--", *cmd], stdout=out, stderr=subprocess.STDOUT,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline, status = time.monotonic() + 180, None
        started = time.monotonic()
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                status, _ = http(url + "/readyz", timeout=5)
                if status == 200:
                    break
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            time.sleep(0.3)
        check("/readyz turns 200", status == 200, f"after {time.monotonic() - started:.1f} s" if status == 200
              else f"status {status}, exit {proc.poll()}: {service_log.read_text()[-1500:]}")
        if status != 200:
            return
        pid = find_service(proc.pid, cmd)
        check("the image's CMD runs (as the container's PID 1 would)", pid is not None, f"pid {pid}")
        if pid is None:
            return
        ids = uids(pid)
        check("it runs as uid 10001", set(ids) == {10001}, f"real, effective, saved, fs uid {ids}")
        imports = run([*base, ctr, "--", "python", "-c",
                       "import importlib.util as u; print([m for m in ('torch', 'model', 'export') if u.find_spec(m)])"], timeout=120)
        check("torch, model and export cannot be imported there", imports.stdout.strip() == "[]", imports.stdout.strip())

        hc = run([*base, *env_args, ctr, "--", *health], check=False, timeout=60)
        check("the HEALTHCHECK command passes while it serves", hc.returncode == 0, f"exit {hc.returncode}")

        png, prompt = scene_png()
        fields = {"prompt": prompt, "num_grasps": "3", "seed": "3"}
        body, headers = multipart(fields, png)
        code, raw = http(url + "/grasp", body, headers)
        answer = json.loads(raw) if code == 200 else {}
        check("/grasp answers 200", code == 200, raw[:300].decode(errors="replace") if code != 200 else
              f"model {answer['model']}, found {answer['found']}, {len(answer['grasps'])} grasps, total {answer['timing_ms']['total']:.1f} ms")
        if code == 200:
            local = local_bundle(Path(args.bundle), answer["model"]["version"])
            mine = local_answer(local, body, headers)
            same = {k: answer[k] for k in ("found", "presence", "grasps", "model", "seed")} == \
                   {k: mine[k] for k in ("found", "presence", "grasps", "model", "seed")}
            best = answer["grasps"][0] if answer["grasps"] else {}
            check(f"/grasp equals the local bundle's answer for seed 3 ({local})", same,
                  f"best x {best.get('x', 0):.1f} y {best.get('y', 0):.1f} angle {best.get('angle', 0):.1f}, "
                  f"presence {answer['presence']:.3f}, {len(answer['grasps'])} grasps"
                  if same else f"image {json.dumps(answer['grasps'][:1])} local {json.dumps(mine['grasps'][:1])}")

        grace = float(env.get("LLGD_DRAIN_SECONDS", 0)) + float(env.get("LLGD_GRACE_SECONDS", 30))
        sent = time.monotonic()
        os.kill(pid, signal.SIGTERM)  # what `docker stop` sends the container's PID 1
        try:
            code = proc.wait(grace + 5)
            seconds = time.monotonic() - sent
            text = service_log.read_text()
            messages = [json.loads(line).get("msg") for line in text.splitlines() if line.startswith("{")]
            # The service re-raises SIGTERM after its clean stop. As a container's PID 1 (Docker)
            # the kernel drops it and the exit status is 0; under buildah run, which has no PID
            # namespace, it ends the process, and buildah says "exited on terminated".
            clean = "Application shutdown complete." in messages and (code == 0 or "subprocess exited on terminated" in text)
            check("SIGTERM ends it cleanly within the drain + grace period", clean and seconds <= grace,
                  f"{' -> '.join(m for m in messages if m and m.startswith(('shutting', 'Application shutdown', 'Finished')))}; "
                  f"buildah exit {code} after {seconds:.1f} s (limit {grace:.0f} s)")
        except subprocess.TimeoutExpired:
            check("SIGTERM ends it cleanly within the drain + grace period", False, f"still running after {grace + 5:.0f} s")
        hc = run([*base, *env_args, ctr, "--", *health], check=False, timeout=60)
        check("the HEALTHCHECK command fails once it is gone", hc.returncode != 0, f"exit {hc.returncode}")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        out.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", default="bundles/default", help="the local bundle the image's answer must equal")
    parser.add_argument("--work", default=str(ROOT / "build" / "image-test"), help="logs and the base's root file system")
    parser.add_argument("--rebuild-base", action="store_true", help="build the stand-in base again")
    parser.add_argument("--keep", action="store_true", help="keep the working container")
    args = parser.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    check = Checks()
    try:
        buildah_usable()
        if args.rebuild_base or not image_exists(BASE):
            with tempfile.TemporaryDirectory(dir=work) as tmp:
                build_base(Path(tmp))
        else:
            log(f"the stand-in base {BASE} is built (--rebuild-base builds it again)")
        build_args, mounts = build_access(pip_settings())
        seconds = build_image(build_args, mounts, work / "build.log")
        log(f"the build took {seconds:.0f} s ({seconds / 60:.1f} min; layers cached by buildah --layers are reused)")
        log(f"image size: {image_size(IMAGE)} (buildah images), of which the stand-in base {image_size(BASE)}")
        check_image(args, check, build_args, mounts)
    except Failed as e:
        print(f"make image-test: {e}", file=sys.stderr)
        return 1
    if check.failed:
        print(f"make image-test: {len(check.failed)} check(s) failed: {', '.join(check.failed)}", file=sys.stderr)
        return 1
    log("all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
