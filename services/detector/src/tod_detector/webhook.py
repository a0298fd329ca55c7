"""Alertmanager-compatible webhook sender: PCADS alerts to ``POST <receiver>/api/v2/alerts``.

Each configured receiver (an Alertmanager base URL such as ``http://alertmanager:9093``; the path
``/api/v2/alerts`` is appended unless the URL already ends in it) gets its own worker thread and
bounded queue, so a dead receiver never holds up another, nor the ingest thread (the store's
change listener only appends to the queues, never waits).

What is sent (:func:`to_postable`, Alertmanager's ``PostableAlert``): ``labels`` (``alertname`` =
the alert kind, ``vehicle_id``, ``kind``, ``severity``, ``intersection_id`` if any, ``source`` =
``pcads-detector``), ``annotations`` (``summary``, ``alert_id``, ``expected``/``observed`` if any,
``lifecycle``), ``startsAt``, ``endsAt`` and ``generatorURL`` (the alert in the detector's REST API).

- A firing alert (detector ``status=firing`` and not resolved by an operator) is sent when it is
  created or changes, and re-sent every ``resend_s`` while it fires (as Prometheus does), with
  ``endsAt`` = now + 4 x ``resend_s``, so Alertmanager resolves it by itself if the detector dies.
- A resolved one (detector ``status=resolved`` or an operator's resolve) is sent once with its
  ``endsAt`` (the alert's end, else now). Suppressed alerts (kept for audit) are not sent, nor
  lifecycle changes that change nothing for Alertmanager (ack, comment).
- A silenced alert (``lifecycle.silenced_by`` not empty) is never sent
  (``tod_detector_webhook_alerts_silenced_total``); it is still stored and shown.
- Delivery: batches of up to ``batch_max`` alerts; a connection error, timeout, 408, 429 or 5xx is
  retried with exponential backoff (``backoff_s`` x 2^n, at most ``backoff_max_s``) up to
  ``max_attempts`` attempts, then the batch is dropped and counted; another 4xx is dropped at once
  (the receiver refused it). A full queue drops the new alert. Everything is counted:
  ``tod_detector_webhook_requests_total{receiver,result}``, ``..._retries_total{receiver}``,
  ``..._alerts_sent_total{receiver}``, ``..._alerts_dropped_total{receiver,reason}``
  (``queue_full``, ``retries_exhausted``, ``rejected``, ``shutdown``), ``..._queue_depth{receiver}``,
  ``..._request_seconds{receiver}``; ``receiver`` is the receiver's ``host:port`` (configured, bounded).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import Any
from urllib.parse import urlsplit

import httpx
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from tod_common.badinput import Throttle
from tod_detector.model import Alert, AlertStatus, LifecycleState
from tod_detector.repository import AlertQuery, AlertRepository, Change

PATH = "/api/v2/alerts"
SOURCE = "pcads-detector"
DROP_REASONS = ("queue_full", "retries_exhausted", "rejected", "shutdown")
RETRY_STATUSES = frozenset({408, 425, 429})
_SENT_ON = frozenset({"created", "updated", "resolve", "unsilenced", "resend"})
_log = logging.getLogger(__name__)


def _iso(dt: datetime) -> str:
    return dt.astimezone(UTC).isoformat().replace("+00:00", "Z")


def firing(alert: Alert) -> bool:
    return alert.status is AlertStatus.FIRING and alert.lifecycle.state is not LifecycleState.RESOLVED


def to_postable(alert: Alert, base_url: str, now: datetime, horizon: timedelta) -> dict[str, Any]:
    """The Alertmanager v2 ``PostableAlert`` of ``alert`` (pure)."""
    labels = {"alertname": alert.kind.value, "vehicle_id": alert.vehicle_id, "kind": alert.kind.value,
              "severity": alert.severity.value, "source": SOURCE}
    if alert.intersection_id:
        labels["intersection_id"] = alert.intersection_id
    annotations = {"summary": alert.summary, "alert_id": alert.id, "lifecycle": alert.lifecycle.state.value}
    for key, value in (("expected", alert.expected), ("observed", alert.observed)):
        if value:
            annotations[key] = value
    ends = now + horizon if firing(alert) else (alert.ends_at or now)
    return {"labels": labels, "annotations": annotations, "startsAt": _iso(alert.starts_at),
            "endsAt": _iso(max(ends, alert.starts_at)),
            "generatorURL": f"{base_url.rstrip('/')}/api/v1/alerts/{alert.id}"}


def receiver_url(url: str) -> str:
    url = url.rstrip("/")
    return url if url.endswith(PATH) else url + PATH


def receiver_label(url: str) -> str:
    parts = urlsplit(url)
    return parts.netloc or url[:64]


class WebhookMetrics:
    def __init__(self, registry: CollectorRegistry, labels: list[str], depth: Callable[[str], float]) -> None:
        self.requests = Counter("tod_detector_webhook_requests", "Webhook POSTs, by receiver and result (ok, failed)",
                                ["receiver", "result"], registry=registry)
        self.retries = Counter("tod_detector_webhook_retries", "Webhook POSTs retried after a failure, by receiver",
                               ["receiver"], registry=registry)
        self.sent = Counter("tod_detector_webhook_alerts_sent", "Alerts delivered to a receiver", ["receiver"],
                            registry=registry)
        self.dropped = Counter("tod_detector_webhook_alerts_dropped",
                               "Alerts not delivered, by receiver and reason (queue_full, retries_exhausted, "
                               "rejected, shutdown)", ["receiver", "reason"], registry=registry)
        self.silenced = Counter("tod_detector_webhook_alerts_silenced", "Alert changes not sent because silenced",
                                registry=registry)
        self.latency = Histogram("tod_detector_webhook_request_seconds", "Webhook POST latency, by receiver",
                                 ["receiver"], registry=registry)
        self.depth = Gauge("tod_detector_webhook_queue_depth", "Alerts waiting to be sent, by receiver", ["receiver"],
                           registry=registry)
        for label in labels:
            self.requests.labels(label, "ok")
            self.requests.labels(label, "failed")
            self.retries.labels(label)
            self.sent.labels(label)
            for reason in DROP_REASONS:
                self.dropped.labels(label, reason)
            self.depth.labels(label).set_function(lambda label=label: depth(label))  # type: ignore[misc]


class _Receiver:
    def __init__(self, url: str, label: str, queue_max: int) -> None:
        self.url = receiver_url(url)
        self.label = label
        self.queue: deque[dict[str, Any]] = deque()
        self.queue_max = queue_max
        self.cond = threading.Condition()
        self.thread: threading.Thread | None = None


class WebhookSender:
    """Sends alert changes to Alertmanager-compatible receivers (see the module doc)."""

    def __init__(self, receivers: list[str], registry: CollectorRegistry, *, base_url: str,
                 queue_max: int = 1000, batch_max: int = 64, max_attempts: int = 6, backoff_s: float = 0.5,
                 backoff_max_s: float = 30.0, timeout_s: float = 5.0, resend_s: float = 60.0,
                 repo: AlertRepository | None = None,
                 clock: Callable[[], datetime] = lambda: datetime.now(UTC)) -> None:
        if queue_max < 1 or batch_max < 1 or max_attempts < 1 or not backoff_s > 0 or not resend_s > 0:
            raise ValueError("queue_max, batch_max, max_attempts >= 1; backoff_s, resend_s > 0")
        labels = [receiver_label(u) for u in receivers]
        self._receivers = [_Receiver(u, label, queue_max) for u, label in zip(receivers, labels, strict=True)]
        self._by_label = {r.label: r for r in self._receivers}
        self.metrics = WebhookMetrics(registry, labels, lambda label: float(len(self._by_label[label].queue)))
        self.base_url = base_url
        self.batch_max = batch_max
        self.max_attempts = max_attempts
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self.timeout_s = timeout_s
        self.resend_s = resend_s
        self.repo = repo
        self._clock = clock
        self._stop = threading.Event()
        self._resender: threading.Thread | None = None
        self._throttle = Throttle(60.0)

    @property
    def receivers(self) -> list[str]:
        return [r.url for r in self._receivers]

    # -- intake (the store's listener: any thread, never blocks) ------------------------------------
    def on_change(self, change: Change) -> None:
        if change.action not in _SENT_ON or not self._receivers:
            return
        self.offer(change.alert, change.action)

    def offer(self, alert: Alert, action: str = "updated") -> None:
        if alert.status is AlertStatus.SUPPRESSED:
            return
        if alert.lifecycle.silenced_by:
            self.metrics.silenced.inc()
            return
        if action == "resend" and not firing(alert):
            return
        body = to_postable(alert, self.base_url, self._clock(), timedelta(seconds=4 * self.resend_s))
        for r in self._receivers:
            with r.cond:
                if len(r.queue) >= r.queue_max:
                    self.metrics.dropped.labels(r.label, "queue_full").inc()
                    self._warn(r, "queue full: alert %s not sent", alert.id)
                    continue
                r.queue.append(body)
                r.cond.notify()

    # -- workers -----------------------------------------------------------------------------------
    def start(self) -> None:
        if not self._receivers:
            return
        for r in self._receivers:
            r.thread = threading.Thread(target=self._run, args=(r,), name=f"webhook-{r.label}", daemon=True)
            r.thread.start()
        if self.repo is not None:
            self._resender = threading.Thread(target=self._resend_loop, name="webhook-resend", daemon=True)
            self._resender.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        for r in self._receivers:
            with r.cond:
                r.cond.notify_all()
        for t in [r.thread for r in self._receivers] + [self._resender]:
            if t is not None:
                t.join(timeout)
        for r in self._receivers:
            with r.cond:
                if r.queue:
                    self.metrics.dropped.labels(r.label, "shutdown").inc(len(r.queue))
                    r.queue.clear()

    def _resend_loop(self) -> None:
        assert self.repo is not None
        while not self._stop.wait(self.resend_s):
            try:
                cursor: str | None = None
                for _ in range(10):  # at most 10,000 firing alerts per round
                    page = self.repo.query(AlertQuery(status=AlertStatus.FIRING), cursor=cursor, limit=1000)
                    for alert in page.items:
                        self.offer(alert, "resend")
                    cursor = page.next_cursor
                    if cursor is None:
                        break
            except Exception as exc:  # the store is down: the next round retries
                self._warn(None, "webhook resend round failed: %r", exc)

    def _run(self, r: _Receiver) -> None:
        with httpx.Client(timeout=self.timeout_s) as client:
            while not self._stop.is_set():
                with r.cond:
                    while not r.queue and not self._stop.is_set():
                        r.cond.wait(1.0)
                    batch = [r.queue.popleft() for _ in range(min(self.batch_max, len(r.queue)))]
                if batch:
                    self._deliver(client, r, batch)

    def _deliver(self, client: httpx.Client, r: _Receiver, batch: list[dict[str, Any]]) -> None:
        for attempt in range(self.max_attempts):
            if attempt:
                self.metrics.retries.labels(r.label).inc()
                if self._stop.wait(min(self.backoff_s * 2 ** (attempt - 1), self.backoff_max_s)):
                    self.metrics.dropped.labels(r.label, "shutdown").inc(len(batch))
                    return
            started = time.perf_counter()
            try:
                response = client.post(r.url, json=batch)
                status = response.status_code
            except httpx.HTTPError as exc:
                status = 0
                self._warn(r, "receiver %s unreachable: %r", r.label, exc)
            finally:
                self.metrics.latency.labels(r.label).observe(time.perf_counter() - started)
            if 200 <= status < 300:
                self.metrics.requests.labels(r.label, "ok").inc()
                self.metrics.sent.labels(r.label).inc(len(batch))
                return
            self.metrics.requests.labels(r.label, "failed").inc()
            if status and status < 500 and status not in RETRY_STATUSES:
                self.metrics.dropped.labels(r.label, "rejected").inc(len(batch))
                self._warn(r, "receiver %s refused %d alerts with %d", r.label, len(batch), status)
                return
        self.metrics.dropped.labels(r.label, "retries_exhausted").inc(len(batch))
        self._warn(r, "receiver %s: %d alerts dropped after %d attempts", r.label, len(batch), self.max_attempts)

    def _warn(self, r: _Receiver | None, msg: str, *args: object) -> None:
        now, held = self._throttle.admit(f"{r.label if r else ''}:{msg}")
        if now:
            _log.warning(msg + "%s", *args, f" (+{held} more since last report)" if held else "")
