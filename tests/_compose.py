"""Read the shipped deployment files without Docker: a Dockerfile's ENV / CMD / ENTRYPOINT and a compose file's
services with compose's own rules (variable interpolation, YAML merge keys, ``command`` / ``entrypoint`` /
``environment`` / ``env_file`` over the image's), so a test can resolve what each container would run.

Only what the shipped files use is supported; anything else (``extends``, ``include``, a build of another
Dockerfile stage) raises instead of being resolved wrongly.
"""

from __future__ import annotations

import json
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

_VAR = re.compile(
    r"\$(?:(?P<dollar>\$)|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>[^}]*))?\}"
    r"|(?P<plain>[A-Za-z_][A-Za-z0-9_]*))"
)


class InterpolationError(ValueError):
    """A ``${VAR:?message}`` whose variable is unset (compose refuses to start)."""


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's variable substitution of one string: ``$$``, ``$VAR``, ``${VAR}``, ``${VAR:-d}``,
    ``${VAR-d}``, ``${VAR:?e}``, ``${VAR?e}``, ``${VAR:+r}``, ``${VAR+r}``."""

    def sub(m: re.Match[str]) -> str:
        if m["dollar"]:
            return "$"
        name = m["braced"] or m["plain"]
        op, arg = m["op"], m["arg"] or ""
        val = env.get(name)
        unset_or_empty = val is None or (val == "" and op is not None and op.startswith(":"))
        if op in (":-", "-"):
            return arg if unset_or_empty else val  # type: ignore[return-value]
        if op in (":?", "?"):
            if unset_or_empty:
                raise InterpolationError(f"{name}: {arg}")
            return val  # type: ignore[return-value]
        if op in (":+", "+"):
            return "" if unset_or_empty else arg
        return val or ""

    return _VAR.sub(sub, value)


def _interpolate_tree(node: Any, env: dict[str, str]) -> Any:
    if isinstance(node, str):
        return interpolate(node, env)
    if isinstance(node, list):
        return [_interpolate_tree(v, env) for v in node]
    if isinstance(node, dict):
        return {k: _interpolate_tree(v, env) for k, v in node.items()}
    return node


@dataclass
class Image:
    """What a Dockerfile's final stage sets: ``env`` (ENV), ``entrypoint`` / ``cmd`` (exec form as a list)."""

    base: list[str] = field(default_factory=list)  # every FROM's image reference
    env: dict[str, str] = field(default_factory=dict)
    entrypoint: list[str] = field(default_factory=list)
    cmd: list[str] = field(default_factory=list)


def _instructions(text: str) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    buf = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def _exec_form(rest: str) -> list[str]:
    if rest.startswith("["):
        return list(json.loads(rest))
    return ["/bin/sh", "-c", rest]


def read_dockerfile(path: Path) -> Image:
    img = Image()
    for word, rest in _instructions(path.read_text()):
        if word == "FROM":
            img.base.append(rest.split()[0])
            if len(img.base) > 1:
                raise NotImplementedError("multi-stage Dockerfiles are not resolved here")
        elif word == "ENV":
            parts = shlex.split(rest)
            if parts and "=" not in parts[0]:  # legacy ``ENV KEY value``
                img.env[parts[0]] = rest.split(None, 1)[1] if len(parts) > 1 else ""
            else:
                for p in parts:
                    k, _, v = p.partition("=")
                    img.env[k] = v
        elif word == "ENTRYPOINT":
            img.entrypoint = _exec_form(rest)
            img.cmd = []  # an ENTRYPOINT resets an inherited CMD
        elif word == "CMD":
            img.cmd = _exec_form(rest)
    return img


def _env_file(path: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#") and "=" in line:
            k, _, v = line.partition("=")
            out[k.strip()] = v.strip().strip("'\"")
    return out


@dataclass
class Service:
    name: str
    spec: dict[str, Any]  # the interpolated service mapping
    image: Image | None  # the Dockerfile it is built from, if any
    dockerfile: Path | None
    env: dict[str, str]  # effective environment in the container
    argv: list[str]  # effective entrypoint + command


def _as_list(value: Any) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return shlex.split(value)
    return [str(v) for v in value]


def load_compose(path: Path, env: dict[str, str]) -> tuple[dict[str, Any], dict[str, Service]]:
    """The interpolated compose document and its services, each with its effective environment and argv.
    ``env`` stands for the shell environment plus the project's ``.env``; raises InterpolationError for a
    required variable that is missing."""
    doc = yaml.safe_load(path.read_text())  # SafeLoader applies ``<<`` merge keys
    for unsupported in ("include",):
        if unsupported in doc:
            raise NotImplementedError(f"{path.name}: {unsupported!r} is not resolved here")
    doc = _interpolate_tree({k: v for k, v in doc.items() if not str(k).startswith("x-")}, env)
    services: dict[str, Service] = {}
    for name, spec in doc.get("services", {}).items():
        if "extends" in spec:
            raise NotImplementedError(f"{name}: 'extends' is not resolved here")
        image = dockerfile = None
        build = spec.get("build")
        if build is not None:
            ctx = path.parent / (build if isinstance(build, str) else build.get("context", "."))
            dockerfile = (ctx / (build.get("dockerfile", "Dockerfile") if isinstance(build, dict) else "Dockerfile"))
            dockerfile = dockerfile.resolve()
            if isinstance(build, dict) and build.get("target"):
                raise NotImplementedError(f"{name}: build targets are not resolved here")
            image = read_dockerfile(dockerfile)
        cenv: dict[str, str] = dict(image.env) if image else {}
        env_files = spec.get("env_file") or []
        for f in [env_files] if isinstance(env_files, str) else env_files:
            cenv.update(_env_file(path.parent / (f if isinstance(f, str) else f["path"])))
        senv = spec.get("environment") or {}
        items = senv.items() if isinstance(senv, dict) else (e.partition("=")[::2] if "=" in e else (e, None)
                                                             for e in senv)
        for k, v in items:
            if v is None:  # ``KEY`` alone: from the shell, dropped when unset
                if k in env:
                    cenv[k] = env[k]
                continue
            cenv[k] = "" if v is None else str(v)
        if "entrypoint" in spec:  # compose: an entrypoint clears the image's CMD too
            argv = _as_list(spec["entrypoint"]) + _as_list(spec.get("command"))
        else:
            ep = image.entrypoint if image else []
            cmd = _as_list(spec["command"]) if "command" in spec else (image.cmd if image else [])
            argv = ep + cmd
        services[name] = Service(name, spec, image, dockerfile, cenv, argv)
    return doc, services


def published(spec: dict[str, Any]) -> list[tuple[str, int]]:
    """A service's published ports as (host address or "" for all, container port)."""
    out = []
    for p in spec.get("ports", []) or []:
        if isinstance(p, dict):
            out.append((str(p.get("host_ip", "")), int(p["target"])))
            continue
        parts = str(p).split("/")[0].split(":")
        host_ip = parts[0] if len(parts) == 3 else ""
        out.append((host_ip, int(parts[-1])))
    return out
