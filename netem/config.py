"""The ``network`` section of a scenario, and the ``--net SPEC`` command-line syntax.

TOML::

    [network.default]
    delay = "100ms"      # or 0.1 (seconds)
    jitter = "10ms"
    loss = 0.2           # or "20%"
    [[network.links]]
    link = "1-2"         # both directions; "1>2" one direction; "*>3" every link into 3
    down = true
    [network.radio]      # a radio whose loss follows the distance (fdir.netem.radio)
    range = 2.5          # m: 50 % packet error rate here (then exponent, width, shadowing)

A selector must name robots of the team and, with two ids, an edge of the topology (only
edges carry y_hat, so a setting on a non-edge would change nothing): ``pair:1-3`` says the
pair is meant even though it is no edge (see :func:`check_links`).

``--net`` (repeatable, applied in order)::

    delay=50ms,jitter=10ms,loss=10%      all links
    1-2:down                             selector ":" settings
    1>2:loss=5%
    pair:1-3:down                        a pair of robots that is not an edge (on purpose)
    ge=p/r/bad/good   ge_p=..,ge_r=..    Gilbert-Elliott (netem order: p r 1-h 1-k)
    reorder=25%  duplicate=1%  rate=100kbit  jitter_dist=normal  up  reset

A setting given for all links replaces that setting in every per-link override too, so
``--net delay=0`` really makes every link instantaneous. ``reset`` starts from an ideal link.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from fdir.netem.errors import NetSpecError
from fdir.netem.links import IDEAL, LinkSettings
from fdir.netem.radio import RadioConfig
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

_SELECTOR = re.compile(r"^\s*(?:(pair)\s*:\s*)?(\d+|\*)\s*([->])\s*(\d+|\*)\s*$",
                       re.IGNORECASE)
PAIR_PREFIX = "pair:"
_SETTING_NAMES = frozenset(LinkSettings.model_fields)


@dataclass(frozen=True, slots=True)
class LinkSelector:
    """``src > dst`` (or both directions); ``None`` is the ``*`` wildcard."""

    src: int | None
    dst: int | None
    both: bool
    pair: bool = False  # "pair:1-3": meant even if 1-3 is not an edge

    def matches(self, src: int, dst: int) -> bool:
        def one(a: int | None, b: int | None) -> bool:
            return (a is None or a == src) and (b is None or b == dst)

        return one(self.src, self.dst) or (self.both and one(self.dst, self.src))


def parse_selector(text: str) -> LinkSelector:
    """``"1-2"`` (both directions), ``"1>2"`` (one), ``*`` for any robot; ``pair:`` in front
    for a pair of robots that is not an edge."""
    m = _SELECTOR.match(text)
    if m is None:
        raise NetSpecError(f"link {text!r}: expected 'A-B' (both directions) or 'A>B', "
                           "A and B robot ids or '*' (or 'pair:A-B' for robots that are "
                           "not neighbours)")
    ids: list[int | None] = []
    for g in (m.group(2), m.group(4)):
        if g == "*":
            ids.append(None)
        elif int(g) < 1:
            raise NetSpecError(f"link {text!r}: robot ids start at 1")
        else:
            ids.append(int(g))
    if ids[0] is not None and ids[0] == ids[1]:
        raise NetSpecError(f"link {text!r}: a link joins two different robots")
    pair = m.group(1) is not None
    if pair and None in ids:
        raise NetSpecError(f"link {text!r}: 'pair:' names two robots, not '*'")
    return LinkSelector(ids[0], ids[1], both=m.group(3) == "-", pair=pair)


def check_links(config: NetworkConfig, ids: Iterable[int],
                edges: Iterable[tuple[int, int]]) -> None:
    """:func:`check_selectors` on every override of ``config``."""
    check_selectors([o.link for o in config.links], ids, edges)


def check_selectors(selectors: Iterable[str], ids: Iterable[int],
                    edges: Iterable[tuple[int, int]]) -> None:
    """Refuse a selector that names a robot outside the team, or two robots that are not
    neighbours (no message crosses such a link, so the setting would silently change
    nothing) unless it says ``pair:``. Raises :class:`NetSpecError` naming the link. The
    CLI, the scenario file and a robot receiving a NetCommand all check with this."""
    team = sorted(set(ids))
    known = set(team)
    pairs = {(min(a, b), max(a, b)) for a, b in edges}
    for link in selectors:
        sel = parse_selector(link)
        for r in (sel.src, sel.dst):
            if r is not None and r not in known:
                raise NetSpecError(f"link {link!r}: robot {r} is not in the team "
                                   f"{team[0]}..{team[-1]}")
        if sel.src is None or sel.dst is None or sel.pair:
            continue
        if (min(sel.src, sel.dst), max(sel.src, sel.dst)) not in pairs:
            near = ", ".join(f"{a}-{b}" for a, b in sorted(pairs)
                             if sel.src in (a, b) or sel.dst in (a, b))
            raise NetSpecError(
                f"link {link!r}: robots {sel.src} and {sel.dst} are not neighbours (their "
                f"links: {near}), so no message crosses it and the setting would change "
                f"nothing; write '{PAIR_PREFIX}{link}' if you mean the pair anyway")


class LinkOverride(LinkSettings):
    """Settings for the links a selector names; only the fields given here override."""

    link: str

    @field_validator("link")
    @classmethod
    def _valid_link(cls, v: str) -> str:
        try:
            parse_selector(v)
        except NetSpecError as exc:
            raise ValueError(str(exc)) from None
        return v.strip()

    @property
    def selector(self) -> LinkSelector:
        return parse_selector(self.link)

    @property
    def changes(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.model_fields_set if k != "link"}


class NetworkConfig(BaseModel):
    """Per-link impairments: a default for every link, then overrides in order; and the
    radio under them all (``radio``: None, no radio; its losses add to every link's).

    ``NetworkConfig()`` is an ideal network.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    default: LinkSettings = IDEAL
    links: tuple[LinkOverride, ...] = ()
    radio: RadioConfig | None = None

    def settings_for(self, src: int, dst: int) -> LinkSettings:
        """The effective settings of link ``src -> dst``."""
        changes: dict[str, Any] = {}
        for o in self.links:
            if o.selector.matches(src, dst):
                changes.update(o.changes)
        return self.default.model_copy(update=changes) if changes else self.default

    @property
    def is_ideal(self) -> bool:
        return self.radio is None and self.default.is_ideal and all(
            self.default.model_copy(update=o.changes).is_ideal for o in self.links
        )

    def with_change(
        self,
        changes: Mapping[str, Any],
        link: str | None = None,
        *,
        replace: bool = False,
    ) -> NetworkConfig:
        """A new config with ``changes`` (validated setting values) applied.

        ``link=None``: every link, the given fields replace the same fields of every override;
        ``replace=True`` first forgets all settings (of those links) for an ideal link. The
        radio is the robots' physics, not a setting: it stays.
        """
        try:
            LinkSettings(**changes)
        except ValidationError as exc:
            raise NetSpecError(_describe(exc)) from None
        if link is None:
            if replace:
                return NetworkConfig(default=LinkSettings(**changes), radio=self.radio)
            kept = []
            for o in self.links:
                rest = {k: v for k, v in o.changes.items() if k not in changes}
                if rest:
                    kept.append(LinkOverride(link=o.link, **rest))
            return NetworkConfig(
                default=self.default.model_copy(update=dict(changes)), links=tuple(kept),
                radio=self.radio,
            )
        parse_selector(link)
        full = LinkSettings(**changes).model_dump() if replace else dict(changes)
        return NetworkConfig(
            default=self.default, links=(*self.links, LinkOverride(link=link, **full)),
            radio=self.radio,
        )


def _describe(exc: ValidationError) -> str:
    parts = []
    for e in exc.errors():
        where = ".".join(str(p) for p in e["loc"]) or "value"
        parts.append(f"{where} = {e.get('input')!r}: {e['msg'].removeprefix('Value error, ')}")
    return "; ".join(parts)


@dataclass(frozen=True, slots=True)
class NetSpec:
    """One parsed ``--net`` spec: which links (``None``: all), which settings, reset or not."""

    link: str | None
    changes: Mapping[str, Any]
    replace: bool = False


_ALIASES = {"dup": "duplicate", "duplication": "duplicate", "jitter-dist": "jitter_dist",
            "distribution": "jitter_dist", "ge_loss_bad": "ge_bad", "ge_loss_good": "ge_good"}


def _complement(value: str, name: str, spec: str) -> float:
    from fdir.netem.units import parse_fraction

    try:
        return 1.0 - parse_fraction(value)
    except ValueError as exc:
        raise NetSpecError(f"--net {spec!r}: {name}={value!r}: {exc}") from None


def parse_net_spec(spec: str) -> NetSpec:
    """Parse one ``--net`` spec (see the module docstring); raises :class:`NetSpecError`."""
    text = spec.strip()
    if not text:
        raise NetSpecError("--net '': empty spec")
    link: str | None = None
    if ":" in text:
        head, text = text.split(":", 1)
        if head.strip().lower() == PAIR_PREFIX[:-1] and ":" in text:
            second, text = text.split(":", 1)
            head = PAIR_PREFIX + second.strip()
        try:
            link = head.strip()
            parse_selector(link)
        except NetSpecError as exc:
            raise NetSpecError(f"--net {spec!r}: {exc}") from None
    if not text.strip():
        raise NetSpecError(f"--net {spec!r}: no settings after the link")
    raw: dict[str, Any] = {}
    replace = False
    for part in (p.strip() for p in text.split(",")):
        if not part:
            raise NetSpecError(f"--net {spec!r}: empty item between commas")
        if "=" not in part:
            flag = part.lower()
            if flag == "down":
                raw["down"] = True
            elif flag == "up":
                raw["down"] = False
            elif flag in ("reset", "ideal", "clear"):
                replace = True
            else:
                raise NetSpecError(f"--net {spec!r}: {part!r} is not 'name=value', 'down', "
                                   "'up' or 'reset'")
            continue
        name, value = (s.strip() for s in part.split("=", 1))
        name = _ALIASES.get(name.lower(), name.lower())
        if name == "ge":
            fields = value.split("/")
            if not 1 <= len(fields) <= 4:
                raise NetSpecError(f"--net {spec!r}: ge={value!r}: expected p[/r[/1-h[/1-k]]]")
            for key, v in zip(("ge_p", "ge_r", "ge_bad", "ge_good"), fields, strict=False):
                raw[key] = v
        elif name == "ge_h":  # classic GE: h = P(no loss | bad)
            raw["ge_bad"] = _complement(value, name, spec)
        elif name == "ge_k":  # k = P(no loss | good)
            raw["ge_good"] = _complement(value, name, spec)
        elif name == "down":
            if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise NetSpecError(f"--net {spec!r}: down={value!r}: expected true or false")
            raw["down"] = value.lower() in ("true", "1", "yes")
        elif name in _SETTING_NAMES:
            raw[name] = value
        else:
            known = ", ".join(sorted(_SETTING_NAMES | {"ge", "ge_h", "ge_k"}))
            raise NetSpecError(f"--net {spec!r}: unknown setting {name!r} (known: {known})")
    try:
        validated = LinkSettings(**raw)
    except ValidationError as exc:
        raise NetSpecError(f"--net {spec!r}: {_describe(exc)}") from None
    changes = {k: getattr(validated, k) for k in raw}
    return NetSpec(link=link, changes=changes, replace=replace)


def combine(config: NetworkConfig, specs: Iterable[str]) -> NetworkConfig:
    """``config`` with the ``--net`` specs applied in order."""
    for spec in specs:
        parsed = parse_net_spec(spec)
        config = config.with_change(parsed.changes, parsed.link, replace=parsed.replace)
    return config


def partition(*groups: Iterable[int]) -> tuple[str, ...]:
    """Selectors of every link between different groups: ``partition([1, 2], [3, 4, 5])``.
    Use each with ``down=True`` to split the team."""
    sets = [sorted(set(g)) for g in groups]
    out: list[str] = []
    for a in range(len(sets)):
        for b in range(a + 1, len(sets)):
            out.extend(f"{i}-{j}" for i in sets[a] for j in sets[b])
    return tuple(out)
