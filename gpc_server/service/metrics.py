"""Prometheus metrics of one service instance, in its own registry (`/metrics` renders it).

Counters and the update-latency histogram are recorded where things happen; queue depth,
buffered packets and the estimators' numeric statistics (rejected factors, merges ...) are read
from the live fleets at scrape time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.packets_accepted = Counter(
            "gpc_packets_accepted",
            "packets stored and acknowledged",
            ["fleet"],
            registry=self.registry,
        )
        self.packets_duplicate = Counter(
            "gpc_packets_duplicate",
            "repeated packets acknowledged, not applied",
            ["fleet"],
            registry=self.registry,
        )
        self.packets_applied = Counter(
            "gpc_packets_applied",
            "packets fed to the estimator",
            ["fleet"],
            registry=self.registry,
        )
        self.requests_refused = Counter(
            "gpc_requests_refused",
            "requests answered 4xx/5xx, by error",
            ["error"],
            registry=self.registry,
        )
        self.update_latency = Histogram(
            "gpc_update_latency_seconds",
            "from a packet's acknowledgement to its pose being readable",
            buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0),
            registry=self.registry,
        )

    def watch(self, fleets: Callable[[], Iterable[Any]]) -> None:
        """Read gauges from `fleets()` (objects with `.gauges() -> dict`) at every scrape."""
        self.registry.register(_FleetCollector(fleets))

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _FleetCollector(Collector):
    def __init__(self, fleets: Callable[[], Iterable[Any]]) -> None:
        self._fleets = fleets

    def collect(self) -> Iterator[Metric]:
        depth = GaugeMetricFamily(
            "gpc_queue_depth", "packets waiting for the worker", labels=["fleet"]
        )
        buffered = GaugeMetricFamily(
            "gpc_packets_buffered", "packets waiting for a seq gap", labels=["fleet"]
        )
        stat = GaugeMetricFamily(
            "gpc_estimator_stat", "numeric statistics of the estimator", labels=["fleet", "stat"]
        )
        for f in self._fleets():
            g = f.gauges()
            depth.add_metric([f.fleet_id], g["queue_depth"])
            buffered.add_metric([f.fleet_id], g["buffered"])
            for key, value in _numbers(g["stats"]):
                stat.add_metric([f.fleet_id, key], value)
        yield from (depth, buffered, stat)


def _numbers(stats: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, float]]:
    """Numeric leaves of nested statistics, keys joined with dots (`counts.factors`)."""
    for key, value in stats.items():
        if isinstance(value, dict):
            yield from _numbers(value, f"{prefix}{key}.")
        elif isinstance(value, int | float) and not isinstance(value, bool):
            yield f"{prefix}{key}", float(value)
