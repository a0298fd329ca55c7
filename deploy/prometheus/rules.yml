# Alerting rules of the PCADS stack (mounted at /etc/prometheus/rules.yml, loaded through
# prometheus.yml's rule_files). Every metric is one the services export: tests/deploy checks
# the names against the services' code and runs `promtool check rules` and
# `promtool test rules rules.test.yml` (every rule, firing and not firing);
# tests/e2e/test_prometheus_real.py evaluates them in a real Prometheus scraping a demo.
#
# severity: critical = page (detection or its evidence is at risk, or an attack is detected),
# warning = look at it today, info = context for the others (an attack of the lab's MITM).
# `job` is the compose service (prometheus.yml names its jobs after them).
#
# New series. A labelled counter child (a rejection reason, a REST-auth failure reason, an
# internal error of the MITM or a simulator, an alert kind/status) exists only from its first
# increment, and increase() cannot count that first step: a new series has no earlier sample.
# So the rules on those counters count the whole value of a series that was not in the
# target's scrape 5 minutes ago while the target was being scraped, and the increase of the
# others:
#   max by (...) (((x unless x offset 5m) and on (job, instance) (up offset 5m == 1)) or increase(x[5m]))
# The new-series part comes first: `or` matches series on their labels without the metric
# name and keeps the left one, so a new series counts with its whole value, not its increase.
# The `up` guard keeps a freshly started Prometheus from counting old totals as new.
groups:
  - name: pcads-availability
    rules:
      - alert: PcadsDetectorDown
        # absent(): the detector's target is gone from the configuration.
        expr: up{job="detector"} == 0 or absent(up{job="detector"})
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "The PCADS detector is down"
          description: "Prometheus cannot scrape the detector for 1 minute: nothing is detected, no alert is stored or published."

      - alert: PcadsServiceDown
        expr: up{job=~"mitm-proxy|vehicle-sim|operator-sim"} == 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} is down"
          description: "Prometheus cannot scrape {{ $labels.instance }} for 2 minutes (the mitm-proxy relays every command and telemetry sample)."

      - alert: PcadsDetectorTelemetryStalled
        # The vehicles publish telemetry and the detector accepts none: the path between them
        # (relay, router, access control, keys) is broken, or the detector's ingest is stuck.
        # A detector that is down is PcadsDetectorDown's.
        expr: >-
          (
              sum(rate(tod_vehicle_sim_telemetry_published_total[2m])) > 0
            unless on ()
              sum(rate(tod_detector_messages_total{stream="telemetry", result="accepted"}[2m])) > 0
          )
          and on () (max(up{job="detector"}) == 1)
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "The detector accepts no telemetry while the vehicles publish it"
          description: "The vehicles publish {{ $value | humanize }} samples/s; the detector accepted none for 2 minutes. Check the mitm-proxy, zenohd and the detector's rejections."

  - name: pcads-detector
    rules:
      - alert: PcadsDetectorIngestLagHigh
        # Typical p99: a few ms. Measured against the sender's clock: a skewed clock shows here too.
        expr: >-
          histogram_quantile(0.99,
            sum by (job, instance, le) (rate(tod_detector_ingest_lag_seconds_bucket[2m]))) > 0.25
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Detector ingest lag p99 is {{ $value | humanizeDuration }}"
          description: "1 % of the messages reach the detector's checks more than 250 ms after they were sent: alerts come late."

      - alert: PcadsDetectorIngestLagCritical
        expr: >-
          histogram_quantile(0.99,
            sum by (job, instance, le) (rate(tod_detector_ingest_lag_seconds_bucket[2m]))) > 1
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "Detector ingest lag p99 is {{ $value | humanizeDuration }}"
          description: "1 % of the messages are checked more than 1 s after they were sent: a forced turn is seen after it is made."

      - alert: PcadsDetectorQueueBacklog
        expr: tod_detector_queue_depth > 1000
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} samples wait for the detector's ingest worker"
          description: "The ingest queue is bounded: once full, samples are dropped (rejected with reason overflow)."

      - alert: PcadsDetectorInternalErrors
        # Every `where` of this counter exists from the detector's start (at 0).
        expr: increase(tod_detector_internal_errors_total[5m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "Detector internal errors in {{ $labels.where }}"
          description: "{{ $value | humanize }} unexpected exceptions in {{ $labels.where }} in 5 minutes; the detector's log has the first traceback of each cause."

      - alert: PcadsDetectorResidualResets
        expr: increase(tod_detector_residual_numeric_resets_total[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "Residual predictors were reset (a state or score was not finite)"
          description: "{{ $value | humanize }} resets in 15 minutes: the physics stage relearns those vehicles and is blind meanwhile."

  - name: pcads-store
    rules:
      - alert: PcadsAlertStoreWriteFailing
        expr: increase(tod_detector_internal_errors_total{where="store"}[5m]) > 0
        labels:
          severity: critical
        annotations:
          summary: "The detector cannot write alerts to its store"
          description: "{{ $value | humanize }} alerts could not be stored in 5 minutes (not in the REST API, not published). Check the /data volume (full, read-only) or PostgreSQL."

      - alert: PcadsAlertStoreDown
        # The PostgreSQL store only (SQLite exports no tod_detector_alerts_store_up).
        expr: tod_detector_alerts_store_up == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "The detector has lost its PostgreSQL alert store"
          description: "New alerts are spooled in memory (tod_detector_alerts_spool_pending, at most 10000) and lost if it fills or the detector stops."

      - alert: PcadsAlertsLost
        expr: increase(tod_detector_alerts_spool_dropped_total[5m]) > 0
        labels:
          severity: critical
        annotations:
          summary: "Alerts were lost ({{ $labels.reason }})"
          description: "{{ $value | humanize }} alerts raised while the alert store was down were dropped in 5 minutes."

      - alert: PcadsAlertStorePruneFailing
        expr: increase(tod_detector_alerts_prune_failures_total[30m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "Alert retention pruning fails"
          description: "{{ $value | humanize }} prune passes failed in 30 minutes: the store grows past its retention."

  - name: pcads-webhook
    # The detector's Alertmanager webhook sender (--webhook-url): PCADS alerts to the on-call's receivers.
    rules:
      - alert: PcadsWebhookAlertsDropped
        # shutdown drops happen when the detector stops (a restart): not counted here.
        expr: increase(tod_detector_webhook_alerts_dropped_total{reason!="shutdown"}[5m]) > 0
        labels:
          severity: critical
        annotations:
          summary: "PCADS alerts not delivered to {{ $labels.receiver }} ({{ $labels.reason }})"
          description: "{{ $value | humanize }} alerts dropped in 5 minutes: nobody is notified of them (they are still in the detector's REST API and console)."

      - alert: PcadsWebhookReceiverFailing
        expr: >-
          sum by (job, instance, receiver) (increase(tod_detector_webhook_requests_total{result="failed"}[5m])) > 0
          unless on (job, instance, receiver)
          sum by (job, instance, receiver) (increase(tod_detector_webhook_requests_total{result="ok"}[5m])) > 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Webhook receiver {{ $labels.receiver }} accepts nothing"
          description: "{{ $value | humanize }} POSTs failed in 5 minutes and none succeeded: alerts are retried with backoff, then dropped."

      - alert: PcadsWebhookQueueBacklog
        # Half the default --webhook-queue-size (1000): once full, new alerts are dropped.
        expr: tod_detector_webhook_queue_depth > 500
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} alerts wait to be sent to {{ $labels.receiver }}"
          description: "The receiver is slow or down; when the queue is full, new alerts are dropped (PcadsWebhookAlertsDropped)."

  - name: pcads-input
    rules:
      - alert: PcadsInputRejected
        # Malformed, out of range, hostile ids, failed authentication, a full queue (new series: see the top).
        expr: >-
          max by (job, instance, reason) (
              ((tod_detector_rejected_messages_total unless tod_detector_rejected_messages_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_detector_rejected_messages_total[5m])
            or
              ((tod_mitm_rejected_messages_total unless tod_mitm_rejected_messages_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_mitm_rejected_messages_total[5m])
            or
              ((tod_vehicle_sim_rejected_messages_total unless tod_vehicle_sim_rejected_messages_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_vehicle_sim_rejected_messages_total[5m])
            or
              ((tod_operator_sim_rejected_messages_total unless tod_operator_sim_rejected_messages_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_operator_sim_rejected_messages_total[5m])
          ) > 10
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} rejects input ({{ $labels.reason }})"
          description: "{{ $value | humanize }} messages rejected with reason {{ $labels.reason }} in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."

      - alert: PcadsMessageAuthFailures
        # SecOC: forged, tampered or replayed messages, or a sender with wrong keys or clock.
        expr: >-
          increase(tod_detector_auth_failures_total[5m]) > 0
          or increase(tod_vehicle_sim_auth_failures_total[5m]) > 0
          or increase(tod_operator_sim_auth_failures_total[5m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $labels.stream }} messages fail authentication ({{ $labels.reason }})"
          description: "{{ $value | humanize }} messages dropped in 5 minutes: someone without the keys injects or rewrites traffic, or a sender's keys or clock are wrong."

      - alert: PcadsRestAuthFailures
        expr: >-
          max by (job, instance, reason) (
              ((tod_detector_http_auth_failures_total unless tod_detector_http_auth_failures_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_detector_http_auth_failures_total[5m])
            or
              ((tod_mitm_http_auth_failures_total unless tod_mitm_http_auth_failures_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_mitm_http_auth_failures_total[5m])
          ) > 5
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: REST writes refused ({{ $labels.reason }})"
          description: "{{ $value | humanize }} writes refused in 5 minutes: a client with a missing or wrong bearer token, or someone guessing it."

      - alert: PcadsRestWritesUnauthenticated
        expr: tod_detector_http_auth_required == 0 or tod_mitm_http_auth_required == 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} accepts REST writes without a token"
          description: "Started with the insecure no-token opt-out (TOD_*_INSECURE_NO_TOKEN): anyone reaching its port can write. Local development only."

  - name: pcads-attacks
    rules:
      - alert: PcadsCriticalAlert
        # The kinds the detector raises as critical (tod_detector.core); the others are in
        # PcadsWarningAlert. Suppressed alerts (explained by a context event) do not count.
        expr: >-
          max by (job, instance, kind) (
              ((tod_detector_alerts_total{status="firing", kind=~"route.wrong_maneuver|integrity.command_mismatch|integrity.auth_failure|integrity.config_change|physics.turn_signature|physics.residual"}
                unless tod_detector_alerts_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_detector_alerts_total{status="firing", kind=~"route.wrong_maneuver|integrity.command_mismatch|integrity.auth_failure|integrity.config_change|physics.turn_signature|physics.residual"}[5m])
          ) > 0
        labels:
          severity: critical
        annotations:
          summary: "PCADS: {{ $labels.kind }} alerts firing"
          description: "{{ $value | humanize }} {{ $labels.kind }} alerts raised or updated in 5 minutes: a vehicle is likely under attack. GET /api/v1/alerts?status=firing&kind={{ $labels.kind }} on the detector."

      - alert: PcadsWarningAlert
        expr: >-
          max by (job, instance, kind) (
              ((tod_detector_alerts_total{status="firing", kind=~"route.off_route|route.time_window|integrity.stream_gap|integrity.unknown_config"}
                unless tod_detector_alerts_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_detector_alerts_total{status="firing", kind=~"route.off_route|route.time_window|integrity.stream_gap|integrity.unknown_config"}[5m])
          ) > 0
        labels:
          severity: warning
        annotations:
          summary: "PCADS: {{ $labels.kind }} alerts firing"
          description: "{{ $value | humanize }} {{ $labels.kind }} alerts raised or updated in 5 minutes. GET /api/v1/alerts?status=firing&kind={{ $labels.kind }} on the detector."

      - alert: PcadsMitmAttackActive
        # max_over_time: an attack can be shorter than a scrape interval.
        expr: max_over_time(tod_mitm_attack_active[2m]) > 0
        labels:
          severity: info
        annotations:
          summary: "An FDI attack of the MITM relay is running"
          description: "Up to {{ $value }} attacks inside their window in the last 2 minutes: the PCADS alerts that follow are expected (GET /api/v1/attacks on the mitm-proxy)."

      - alert: PcadsMitmTrafficModified
        expr: >-
          sum by (job, instance) (increase(tod_mitm_commands_total{result="modified"}[5m]))
          + sum by (job, instance) (increase(tod_mitm_telemetry_total{result="rewritten"}[5m]))
          + sum by (job, instance) (increase(tod_mitm_spoofed_messages_total[5m]))
          > 0
        labels:
          severity: info
        annotations:
          summary: "The MITM relay modified {{ $value | humanize }} messages in 5 minutes"
          description: "Commands modified, telemetry rewritten or spoofed, context forged: an attack ran, however short."

  - name: pcads-services
    rules:
      - alert: PcadsServiceInternalErrors
        expr: >-
          max by (job, instance, where) (
              ((tod_mitm_internal_errors_total unless tod_mitm_internal_errors_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_mitm_internal_errors_total[5m])
            or
              ((tod_vehicle_sim_internal_errors_total unless tod_vehicle_sim_internal_errors_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_vehicle_sim_internal_errors_total[5m])
            or
              ((tod_operator_sim_internal_errors_total unless tod_operator_sim_internal_errors_total offset 5m)
                and on (job, instance) (up offset 5m == 1))
            or
              increase(tod_operator_sim_internal_errors_total[5m])
          ) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: internal errors in {{ $labels.where }}"
          description: "{{ $value | humanize }} unexpected exceptions in 5 minutes; the service's log has the first traceback of each cause."

      - alert: PcadsVehicleFailsafe
        expr: tod_vehicle_sim_failsafe_vehicles > 0
        for: 30s
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} vehicles in command-timeout failsafe"
          description: "They received no command for their timeout and stopped: the operator link (operator-sim, mitm-proxy, zenohd) is broken for them."
