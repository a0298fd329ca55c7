// A live event stream that survives a detector restart. The browser's EventSource retries by itself after a
// network error (resending Last-Event-ID); when the stream is refused (not served, or an error response) it is
// reopened with ?last_event_id= after a growing delay. Whenever the stream is not delivering, the page polls
// the REST API instead, so it degrades to "polling" rather than going blank.
export class LiveStream {
  constructor({ url, event, onData, onState, poll = null, pollMs = 2000, retryMs = 2000, maxRetryMs = 30000,
    dataTimeoutMs = 0, pollAfterMs = 4000 }) {
    Object.assign(this, { url, event, onData, onState, poll, pollMs, retryMs, maxRetryMs, dataTimeoutMs, pollAfterMs });
    this.lastId = null;
    this.es = null;
    this.delay = retryMs;
    this.pollTimer = null;
    this.reopenTimer = null;
    this.watchdog = null;
    this.graceTimer = null;
    this.state = "connecting";
  }

  start() {
    this.open();
    this.grace();
    return this;
  }

  setState(state) {
    if (state === this.state) return;
    this.state = state;
    if (this.onState) this.onState(state);
  }

  live() {
    clearTimeout(this.graceTimer);
    this.stopPolling();
    this.delay = this.retryMs;
    this.setState("live");
  }

  grace() {  // not delivering for a while: poll in the meantime
    clearTimeout(this.graceTimer);
    this.graceTimer = setTimeout(() => { if (this.state !== "live") this.startPolling(); }, this.pollAfterMs);
  }

  arm() {
    if (!this.dataTimeoutMs) return;
    clearTimeout(this.watchdog);
    this.watchdog = setTimeout(() => {
      if (this.state === "live") this.setState("reconnecting");
      this.startPolling();
    }, this.dataTimeoutMs);
  }

  open() {
    clearTimeout(this.reopenTimer);
    const sep = this.url.includes("?") ? "&" : "?";
    const url = this.lastId ? `${this.url}${sep}last_event_id=${encodeURIComponent(this.lastId)}` : this.url;
    let es;
    try {
      es = new EventSource(url);
    } catch {
      this.refused();
      return;
    }
    this.es = es;
    es.addEventListener("open", () => {
      if (this.dataTimeoutMs) this.arm(); else this.live();
    });
    es.addEventListener(this.event, (e) => {
      if (e.lastEventId) this.lastId = e.lastEventId;
      let data;
      try { data = JSON.parse(e.data); } catch { return; }
      if (this.dataTimeoutMs) { this.live(); this.arm(); }
      this.onData(data, e);
    });
    es.addEventListener("error", () => {
      if (es.readyState === EventSource.CLOSED) {
        this.es = null;
        this.refused();
      } else {
        this.setState("reconnecting");  // the browser retries by itself, with Last-Event-ID
        this.grace();
      }
    });
  }

  refused() {
    this.setState("reconnecting");
    this.startPolling();
    this.reopenTimer = setTimeout(() => this.open(), this.delay);
    this.delay = Math.min(this.maxRetryMs, this.delay * 2);
  }

  startPolling() {
    if (!this.poll || this.pollTimer) return;
    const tick = async () => {
      try {
        await this.poll();
        if (this.pollTimer && this.state !== "live") this.setState("polling");
      } catch { /* the detector may be down: the next tick retries */ }
      if (this.pollTimer) this.pollTimer = setTimeout(tick, this.pollMs);
    };
    this.pollTimer = setTimeout(tick, 0);
  }

  stopPolling() {
    clearTimeout(this.pollTimer);
    this.pollTimer = null;
  }
}
