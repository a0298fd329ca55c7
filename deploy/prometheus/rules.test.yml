# Unit tests of rules.yml: promtool test rules deploy/prometheus/rules.test.yml
# (run by tests/deploy/test_prometheus_rules.py, which also checks that every alert of
# rules.yml is tested here both firing and not firing).
#
# Series values: 'a+bxN' = a, a+b, ... (N+1 samples), '_' = no sample, one sample per
# `interval`. An alert listed in exp_alerts is firing at eval_time (pending ones are not
# listed); `exp_alerts: []` asserts it is not firing.
rule_files:
  - rules.yml

evaluation_interval: 15s

tests:
  # ---------------------------------------------------------------- availability
  - name: detector down for longer than 1 minute, then back
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '1x3 0x8 1x8'  # down from 1m to 3m
      - series: 'up{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '1x20'
    alert_rule_test:
      - eval_time: 1m30s  # down for 30 s: pending only
        alertname: PcadsDetectorDown
        exp_alerts: []
      - eval_time: 2m30s
        alertname: PcadsDetectorDown
        exp_alerts:
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "The PCADS detector is down"
              description: "Prometheus cannot scrape the detector for 1 minute: nothing is detected, no alert is stored or published."
      - eval_time: 2m30s  # the detector is not one of the other services
        alertname: PcadsServiceDown
        exp_alerts: []
      - eval_time: 4m
        alertname: PcadsDetectorDown
        exp_alerts: []

  - name: the detector's target is missing from the configuration
    interval: 15s
    input_series:
      - series: 'up{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '1x20'
    alert_rule_test:
      - eval_time: 2m
        alertname: PcadsDetectorDown
        exp_alerts:
          - exp_labels: {severity: critical, job: detector}
            exp_annotations:
              summary: "The PCADS detector is down"
              description: "Prometheus cannot scrape the detector for 1 minute: nothing is detected, no alert is stored or published."

  - name: the relay is down for 2 minutes, the simulators are up
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '1x20'
      - series: 'up{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '0x20'
      - series: 'up{job="vehicle-sim", instance="vehicle-sim:9101"}'
        values: '1x20'
      - series: 'up{job="operator-sim", instance="operator-sim:9102"}'
        values: '1x20'
    alert_rule_test:
      - eval_time: 1m
        alertname: PcadsServiceDown
        exp_alerts: []
      - eval_time: 2m30s
        alertname: PcadsServiceDown
        exp_alerts:
          - exp_labels: {severity: warning, job: mitm-proxy, instance: "mitm-proxy:8082"}
            exp_annotations:
              summary: "mitm-proxy is down"
              description: "Prometheus cannot scrape mitm-proxy:8082 for 2 minutes (the mitm-proxy relays every command and telemetry sample)."
      - eval_time: 2m30s
        alertname: PcadsDetectorDown
        exp_alerts: []

  - name: the vehicles publish telemetry, the detector accepts none
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '1x40'
      - series: 'tod_vehicle_sim_telemetry_published_total{job="vehicle-sim", instance="vehicle-sim:9101"}'
        values: '0+300x40'  # 20 samples/s
      - series: 'tod_detector_messages_total{job="detector", instance="detector:8080", stream="telemetry", result="accepted"}'
        values: '5000x40'
      - series: 'tod_detector_messages_total{job="detector", instance="detector:8080", stream="telemetry", result="rejected"}'
        values: '0+300x40'
    alert_rule_test:
      - eval_time: 1m
        alertname: PcadsDetectorTelemetryStalled
        exp_alerts: []
      - eval_time: 3m
        alertname: PcadsDetectorTelemetryStalled
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "The detector accepts no telemetry while the vehicles publish it"
              description: "The vehicles publish 20 samples/s; the detector accepted none for 2 minutes. Check the mitm-proxy, zenohd and the detector's rejections."

  - name: the detector is down (PcadsDetectorDown's), so its telemetry stops
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '0x40'
      - series: 'tod_vehicle_sim_telemetry_published_total{job="vehicle-sim", instance="vehicle-sim:9101"}'
        values: '0+300x40'
    alert_rule_test:
      - eval_time: 3m
        alertname: PcadsDetectorTelemetryStalled
        exp_alerts: []
      - eval_time: 3m
        alertname: PcadsDetectorDown
        exp_alerts:
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "The PCADS detector is down"
              description: "Prometheus cannot scrape the detector for 1 minute: nothing is detected, no alert is stored or published."

  - name: telemetry flows to the detector, or the fleet is parked
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '1x40'
      - series: 'tod_vehicle_sim_telemetry_published_total{job="vehicle-sim", instance="vehicle-sim:9101"}'
        values: '0+300x20 6000x20'  # publishing for 5 minutes, then parked
      - series: 'tod_detector_messages_total{job="detector", instance="detector:8080", stream="telemetry", result="accepted"}'
        values: '0+300x20 6000x20'
    alert_rule_test:
      - eval_time: 4m
        alertname: PcadsDetectorTelemetryStalled
        exp_alerts: []
      - eval_time: 10m
        alertname: PcadsDetectorTelemetryStalled
        exp_alerts: []

  # ---------------------------------------------------------------- detector
  - name: ingest lag p99 between 250 ms and 1 s
    interval: 15s
    input_series:
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="0.1"}'
        values: '0x40'
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="0.25"}'
        values: '0x40'
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="0.5"}'
        values: '0+100x40'
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="1"}'
        values: '0+100x40'
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="+Inf"}'
        values: '0+100x40'
    alert_rule_test:
      - eval_time: 1m  # not for 2 minutes yet
        alertname: PcadsDetectorIngestLagHigh
        exp_alerts: []
      - eval_time: 4m
        alertname: PcadsDetectorIngestLagHigh
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "Detector ingest lag p99 is 497.5ms"
              description: "1 % of the messages reach the detector's checks more than 250 ms after they were sent: alerts come late."
      - eval_time: 4m
        alertname: PcadsDetectorIngestLagCritical
        exp_alerts: []

  - name: ingest lag p99 above 1 s
    interval: 15s
    input_series:
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="1"}'
        values: '0x40'
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="2.5"}'
        values: '0+100x40'
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="+Inf"}'
        values: '0+100x40'
    alert_rule_test:
      - eval_time: 4m
        alertname: PcadsDetectorIngestLagCritical
        exp_alerts:
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "Detector ingest lag p99 is 2.485s"
              description: "1 % of the messages are checked more than 1 s after they were sent: a forced turn is seen after it is made."
      - eval_time: 4m
        alertname: PcadsDetectorIngestLagHigh
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "Detector ingest lag p99 is 2.485s"
              description: "1 % of the messages reach the detector's checks more than 250 ms after they were sent: alerts come late."

  - name: ingest lag of a few ms
    interval: 15s
    input_series:
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="0.005"}'
        values: '0+100x40'
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="0.25"}'
        values: '0+100x40'
      - series: 'tod_detector_ingest_lag_seconds_bucket{job="detector", instance="detector:8080", le="+Inf"}'
        values: '0+100x40'
    alert_rule_test:
      - eval_time: 5m
        alertname: PcadsDetectorIngestLagHigh
        exp_alerts: []
      - eval_time: 5m
        alertname: PcadsDetectorIngestLagCritical
        exp_alerts: []

  - name: ingest queue backlog, held and brief
    interval: 15s
    input_series:
      - series: 'tod_detector_queue_depth{job="detector", instance="detector:8080"}'
        values: '5000x12'
      - series: 'tod_detector_queue_depth{job="detector", instance="detector-2:8080"}'
        values: '5000x2 10x10'  # 30 s over the threshold
    alert_rule_test:
      - eval_time: 30s  # not for 1 minute yet
        alertname: PcadsDetectorQueueBacklog
        exp_alerts: []
      - eval_time: 2m  # detector-2 was over the threshold for 30 s only
        alertname: PcadsDetectorQueueBacklog
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "5000 samples wait for the detector's ingest worker"
              description: "The ingest queue is bounded: once full, samples are dropped (rejected with reason overflow)."

  - name: detector internal errors and residual resets, then quiet
    interval: 1m
    input_series:
      - series: 'tod_detector_internal_errors_total{job="detector", instance="detector:8080", where="check.route"}'
        values: '0 0 2 2x20'
      - series: 'tod_detector_internal_errors_total{job="detector", instance="detector:8080", where="sweep"}'
        values: '0x22'
      - series: 'tod_detector_residual_numeric_resets_total{job="detector", instance="detector:8080"}'
        values: '0 0 1 1x30'
    alert_rule_test:
      - eval_time: 3m
        alertname: PcadsDetectorInternalErrors
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080", where: check.route}
            exp_annotations:
              summary: "Detector internal errors in check.route"
              description: "2 unexpected exceptions in check.route in 5 minutes; the detector's log has the first traceback of each cause."
      - eval_time: 3m  # not a store error
        alertname: PcadsAlertStoreWriteFailing
        exp_alerts: []
      - eval_time: 3m
        alertname: PcadsDetectorResidualResets
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "Residual predictors were reset (a state or score was not finite)"
              description: "1 resets in 15 minutes: the physics stage relearns those vehicles and is blind meanwhile."
      - eval_time: 10m
        alertname: PcadsDetectorInternalErrors
        exp_alerts: []
      - eval_time: 20m
        alertname: PcadsDetectorResidualResets
        exp_alerts: []

  # ---------------------------------------------------------------- the alert store
  - name: alerts cannot be stored
    interval: 1m
    input_series:
      - series: 'tod_detector_internal_errors_total{job="detector", instance="detector:8080", where="store"}'
        values: '0 0 3 3x10'
    alert_rule_test:
      - eval_time: 1m
        alertname: PcadsAlertStoreWriteFailing
        exp_alerts: []
      - eval_time: 3m
        alertname: PcadsAlertStoreWriteFailing
        exp_alerts:
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080", where: store}
            exp_annotations:
              summary: "The detector cannot write alerts to its store"
              description: "3 alerts could not be stored in 5 minutes (not in the REST API, not published). Check the /data volume (full, read-only) or PostgreSQL."

  - name: the PostgreSQL store goes away and alerts are dropped from the spool
    interval: 15s
    input_series:
      - series: 'tod_detector_alerts_store_up{job="detector", instance="detector:8080"}'
        values: '1x3 0x12 1x8'  # down from 1m to 4m
      - series: 'tod_detector_alerts_spool_dropped_total{job="detector", instance="detector:8080", reason="full"}'
        values: '0x8 0+50x4 200x20'  # drops between 2m and 3m
      - series: 'tod_detector_alerts_spool_dropped_total{job="detector", instance="detector:8080", reason="shutdown"}'
        values: '0x32'
    alert_rule_test:
      - eval_time: 1m30s
        alertname: PcadsAlertStoreDown
        exp_alerts: []
      - eval_time: 3m
        alertname: PcadsAlertStoreDown
        exp_alerts:
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "The detector has lost its PostgreSQL alert store"
              description: "New alerts are spooled in memory (tod_detector_alerts_spool_pending, at most 10000) and lost if it fills or the detector stops."
      - eval_time: 3m
        alertname: PcadsAlertsLost
        exp_alerts:
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080", reason: full}
            exp_annotations:
              summary: "Alerts were lost (full)"
              description: "150 alerts raised while the alert store was down were dropped in 5 minutes."
      - eval_time: 5m
        alertname: PcadsAlertStoreDown
        exp_alerts: []
      - eval_time: 9m
        alertname: PcadsAlertsLost
        exp_alerts: []

  - name: pruning fails, then works again
    interval: 5m
    input_series:
      - series: 'tod_detector_alerts_prune_failures_total{job="detector", instance="detector:8080"}'
        values: '0 1 1x20'
    alert_rule_test:
      - eval_time: 10m
        alertname: PcadsAlertStorePruneFailing
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "Alert retention pruning fails"
              description: "1 prune passes failed in 30 minutes: the store grows past its retention."
      - eval_time: 60m
        alertname: PcadsAlertStorePruneFailing
        exp_alerts: []

  # ---------------------------------------------------------------- the webhook sender
  - name: a receiver that is down, then back
    interval: 15s
    input_series:
      - series: 'tod_detector_webhook_requests_total{job="detector", instance="detector:8080", receiver="alertmanager:9093", result="failed"}'
        values: '0+2x20 40x20'  # failing for 5 minutes
      - series: 'tod_detector_webhook_requests_total{job="detector", instance="detector:8080", receiver="alertmanager:9093", result="ok"}'
        values: '10x20 10+1x20'  # then delivering again
      - series: 'tod_detector_webhook_alerts_dropped_total{job="detector", instance="detector:8080", receiver="alertmanager:9093", reason="retries_exhausted"}'
        values: '0x4 0+6x4 24x31'  # 24 dropped between 1m15s and 2m15s (18 by 2m)
      - series: 'tod_detector_webhook_alerts_dropped_total{job="detector", instance="detector:8080", receiver="alertmanager:9093", reason="shutdown"}'
        values: '0x20 0+5x20'  # the detector restarting
    alert_rule_test:
      - eval_time: 45s  # failing, not for 1 minute yet
        alertname: PcadsWebhookReceiverFailing
        exp_alerts: []
      - eval_time: 2m
        alertname: PcadsWebhookReceiverFailing
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080", receiver: "alertmanager:9093"}
            exp_annotations:
              summary: "Webhook receiver alertmanager:9093 accepts nothing"
              description: "16 POSTs failed in 5 minutes and none succeeded: alerts are retried with backoff, then dropped."
      - eval_time: 2m
        alertname: PcadsWebhookAlertsDropped
        exp_alerts:
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080", receiver: "alertmanager:9093", reason: retries_exhausted}
            exp_annotations:
              summary: "PCADS alerts not delivered to alertmanager:9093 (retries_exhausted)"
              description: "18 alerts dropped in 5 minutes: nobody is notified of them (they are still in the detector's REST API and console)."
      - eval_time: 8m  # delivering again; only shutdown drops since
        alertname: PcadsWebhookReceiverFailing
        exp_alerts: []
      - eval_time: 8m
        alertname: PcadsWebhookAlertsDropped
        exp_alerts: []

  - name: the webhook queue fills and stays full, then drains
    interval: 15s
    input_series:
      - series: 'tod_detector_webhook_queue_depth{job="detector", instance="detector:8080", receiver="alertmanager:9093"}'
        values: '0+100x10 1000x20 0x10'  # over 500 from 1m30s to 7m30s
    alert_rule_test:
      - eval_time: 4m  # not for 5 minutes yet
        alertname: PcadsWebhookQueueBacklog
        exp_alerts: []
      - eval_time: 7m
        alertname: PcadsWebhookQueueBacklog
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080", receiver: "alertmanager:9093"}
            exp_annotations:
              summary: "1000 alerts wait to be sent to alertmanager:9093"
              description: "The receiver is slow or down; when the queue is full, new alerts are dropped (PcadsWebhookAlertsDropped)."
      - eval_time: 9m
        alertname: PcadsWebhookQueueBacklog
        exp_alerts: []

  # ---------------------------------------------------------------- bad input
  - name: a new rejection reason appears in each service (its first burst counts)
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '1x60'
      - series: 'up{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '1x60'
      - series: 'up{job="vehicle-sim", instance="vehicle-sim:9101"}'
        values: '1x60'
      - series: 'up{job="operator-sim", instance="operator-sim:9102"}'
        values: '1x60'
      # absent for 6 minutes, then 40 at once and no more
      - series: 'tod_detector_rejected_messages_total{job="detector", instance="detector:8080", reason="malformed"}'
        values: '_x23 40x36'
      - series: 'tod_mitm_rejected_messages_total{job="mitm-proxy", instance="mitm-proxy:8082", reason="bad_vehicle_id"}'
        values: '_x23 40x36'
      - series: 'tod_vehicle_sim_rejected_messages_total{job="vehicle-sim", instance="vehicle-sim:9101", reason="auth"}'
        values: '_x23 40x36'
      - series: 'tod_operator_sim_rejected_messages_total{job="operator-sim", instance="operator-sim:9102", reason="out_of_range"}'
        values: '_x23 40x36'
      # a new reason with a few only
      - series: 'tod_detector_rejected_messages_total{job="detector", instance="detector:8080", reason="overflow"}'
        values: '_x23 3x36'
    alert_rule_test:
      - eval_time: 5m
        alertname: PcadsInputRejected
        exp_alerts: []
      - eval_time: 6m30s
        alertname: PcadsInputRejected
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080", reason: malformed}
            exp_annotations:
              summary: "detector rejects input (malformed)"
              description: "40 messages rejected with reason malformed in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."
          - exp_labels: {severity: warning, job: mitm-proxy, instance: "mitm-proxy:8082", reason: bad_vehicle_id}
            exp_annotations:
              summary: "mitm-proxy rejects input (bad_vehicle_id)"
              description: "40 messages rejected with reason bad_vehicle_id in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."
          - exp_labels: {severity: warning, job: vehicle-sim, instance: "vehicle-sim:9101", reason: auth}
            exp_annotations:
              summary: "vehicle-sim rejects input (auth)"
              description: "40 messages rejected with reason auth in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."
          - exp_labels: {severity: warning, job: operator-sim, instance: "operator-sim:9102", reason: out_of_range}
            exp_annotations:
              summary: "operator-sim rejects input (out_of_range)"
              description: "40 messages rejected with reason out_of_range in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."
      - eval_time: 13m  # nothing new for over 5 minutes
        alertname: PcadsInputRejected
        exp_alerts: []

  - name: rejections keep rising on existing series; a trickle does not alert
    interval: 1m
    input_series:
      - series: 'tod_detector_rejected_messages_total{job="detector", instance="detector:8080", reason="malformed"}'
        values: '0+20x10'
      - series: 'tod_mitm_rejected_messages_total{job="mitm-proxy", instance="mitm-proxy:8082", reason="malformed"}'
        values: '0+20x10'
      - series: 'tod_vehicle_sim_rejected_messages_total{job="vehicle-sim", instance="vehicle-sim:9101", reason="malformed"}'
        values: '0+20x10'
      - series: 'tod_operator_sim_rejected_messages_total{job="operator-sim", instance="operator-sim:9102", reason="malformed"}'
        values: '0+20x10'
      - series: 'tod_operator_sim_rejected_messages_total{job="operator-sim", instance="operator-sim:9102", reason="non_finite"}'
        values: '0+1x10'
    alert_rule_test:
      - eval_time: 8m
        alertname: PcadsInputRejected
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080", reason: malformed}
            exp_annotations:
              summary: "detector rejects input (malformed)"
              description: "100 messages rejected with reason malformed in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."
          - exp_labels: {severity: warning, job: mitm-proxy, instance: "mitm-proxy:8082", reason: malformed}
            exp_annotations:
              summary: "mitm-proxy rejects input (malformed)"
              description: "100 messages rejected with reason malformed in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."
          - exp_labels: {severity: warning, job: vehicle-sim, instance: "vehicle-sim:9101", reason: malformed}
            exp_annotations:
              summary: "vehicle-sim rejects input (malformed)"
              description: "100 messages rejected with reason malformed in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."
          - exp_labels: {severity: warning, job: operator-sim, instance: "operator-sim:9102", reason: malformed}
            exp_annotations:
              summary: "operator-sim rejects input (malformed)"
              description: "100 messages rejected with reason malformed in 5 minutes: a sender is broken or hostile (the service's log names the first of each reason)."

  - name: a freshly started Prometheus does not count old totals as new
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '1x30'
      - series: 'tod_detector_rejected_messages_total{job="detector", instance="detector:8080", reason="malformed"}'
        values: '4000x30'
      - series: 'up{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '1x30'
      - series: 'tod_mitm_http_auth_failures_total{job="mitm-proxy", instance="mitm-proxy:8082", reason="wrong"}'
        values: '4000x30'
      - series: 'tod_detector_alerts_total{job="detector", instance="detector:8080", kind="physics.residual", status="firing"}'
        values: '7x30'
      - series: 'tod_detector_alerts_total{job="detector", instance="detector:8080", kind="route.off_route", status="firing"}'
        values: '7x30'
      - series: 'tod_mitm_internal_errors_total{job="mitm-proxy", instance="mitm-proxy:8082", where="control"}'
        values: '7x30'
    alert_rule_test:
      - eval_time: 2m
        alertname: PcadsInputRejected
        exp_alerts: []
      - eval_time: 2m
        alertname: PcadsRestAuthFailures
        exp_alerts: []
      - eval_time: 2m
        alertname: PcadsCriticalAlert
        exp_alerts: []
      - eval_time: 2m
        alertname: PcadsWarningAlert
        exp_alerts: []
      - eval_time: 2m
        alertname: PcadsServiceInternalErrors
        exp_alerts: []

  - name: message authentication failures
    interval: 1m
    input_series:
      - series: 'tod_detector_auth_failures_total{job="detector", instance="detector:8080", stream="telemetry", reason="bad_tag"}'
        values: '0 0 4 4x10'
      - series: 'tod_detector_auth_failures_total{job="detector", instance="detector:8080", stream="telemetry", reason="stale"}'
        values: '0x12'
      - series: 'tod_vehicle_sim_auth_failures_total{job="vehicle-sim", instance="vehicle-sim:9101", stream="cmd/vehicle", reason="missing"}'
        values: '0 0 4 4x10'
      - series: 'tod_operator_sim_auth_failures_total{job="operator-sim", instance="operator-sim:9102", stream="telemetry", reason="unknown_key"}'
        values: '0 0 4 4x10'
    alert_rule_test:
      - eval_time: 1m
        alertname: PcadsMessageAuthFailures
        exp_alerts: []
      - eval_time: 3m
        alertname: PcadsMessageAuthFailures
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080", stream: telemetry, reason: bad_tag}
            exp_annotations:
              summary: "detector: telemetry messages fail authentication (bad_tag)"
              description: "4 messages dropped in 5 minutes: someone without the keys injects or rewrites traffic, or a sender's keys or clock are wrong."
          - exp_labels: {severity: warning, job: vehicle-sim, instance: "vehicle-sim:9101", stream: cmd/vehicle, reason: missing}
            exp_annotations:
              summary: "vehicle-sim: cmd/vehicle messages fail authentication (missing)"
              description: "4 messages dropped in 5 minutes: someone without the keys injects or rewrites traffic, or a sender's keys or clock are wrong."
          - exp_labels: {severity: warning, job: operator-sim, instance: "operator-sim:9102", stream: telemetry, reason: unknown_key}
            exp_annotations:
              summary: "operator-sim: telemetry messages fail authentication (unknown_key)"
              description: "4 messages dropped in 5 minutes: someone without the keys injects or rewrites traffic, or a sender's keys or clock are wrong."
      - eval_time: 10m
        alertname: PcadsMessageAuthFailures
        exp_alerts: []

  - name: REST writes refused, new and rising; a few typos do not alert
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '1x60'
      - series: 'up{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '1x60'
      - series: 'tod_detector_http_auth_failures_total{job="detector", instance="detector:8080", reason="missing"}'
        values: '_x23 20x36'
      - series: 'tod_mitm_http_auth_failures_total{job="mitm-proxy", instance="mitm-proxy:8082", reason="wrong"}'
        values: '0+1x60'
      - series: 'tod_mitm_http_auth_failures_total{job="mitm-proxy", instance="mitm-proxy:8082", reason="malformed"}'
        values: '_x23 2x36'
    alert_rule_test:
      - eval_time: 1m  # 4 wrong tokens so far
        alertname: PcadsRestAuthFailures
        exp_alerts: []
      - eval_time: 6m30s
        alertname: PcadsRestAuthFailures
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080", reason: missing}
            exp_annotations:
              summary: "detector: REST writes refused (missing)"
              description: "20 writes refused in 5 minutes: a client with a missing or wrong bearer token, or someone guessing it."
          - exp_labels: {severity: warning, job: mitm-proxy, instance: "mitm-proxy:8082", reason: wrong}
            exp_annotations:
              summary: "mitm-proxy: REST writes refused (wrong)"
              description: "20 writes refused in 5 minutes: a client with a missing or wrong bearer token, or someone guessing it."

  - name: a service runs without a REST token
    interval: 15s
    input_series:
      - series: 'tod_detector_http_auth_required{job="detector", instance="detector:8080"}'
        values: '0x8'
      - series: 'tod_mitm_http_auth_required{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '1x8'
    alert_rule_test:
      - eval_time: 1m
        alertname: PcadsRestWritesUnauthenticated
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080"}
            exp_annotations:
              summary: "detector accepts REST writes without a token"
              description: "Started with the insecure no-token opt-out (TOD_*_INSECURE_NO_TOKEN): anyone reaching its port can write. Local development only."

  - name: every service requires its REST token
    interval: 15s
    input_series:
      - series: 'tod_detector_http_auth_required{job="detector", instance="detector:8080"}'
        values: '1x8'
      - series: 'tod_mitm_http_auth_required{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '1x8'
    alert_rule_test:
      - eval_time: 1m
        alertname: PcadsRestWritesUnauthenticated
        exp_alerts: []

  # ---------------------------------------------------------------- attacks and PCADS alerts
  - name: the detector raises its first wrong-manoeuvre and off-route alerts, a suppressed one, and updates an old kind
    interval: 15s
    input_series:
      - series: 'up{job="detector", instance="detector:8080"}'
        values: '1x60'
      - series: 'tod_detector_alerts_total{job="detector", instance="detector:8080", kind="route.wrong_maneuver", status="firing"}'
        values: '_x23 1x36'
      - series: 'tod_detector_alerts_total{job="detector", instance="detector:8080", kind="route.wrong_maneuver", status="suppressed"}'
        values: '_x23 1x36'
      - series: 'tod_detector_alerts_total{job="detector", instance="detector:8080", kind="route.off_route", status="firing"}'
        values: '_x23 1x36'
      - series: 'tod_detector_alerts_total{job="detector", instance="detector:8080", kind="integrity.command_mismatch", status="firing"}'
        values: '3x23 3+1x4 7x32'
      - series: 'tod_detector_alerts_total{job="detector", instance="detector:8080", kind="physics.residual", status="resolved"}'
        values: '_x23 1x36'
    alert_rule_test:
      - eval_time: 5m
        alertname: PcadsCriticalAlert
        exp_alerts: []
      - eval_time: 5m
        alertname: PcadsWarningAlert
        exp_alerts: []
      - eval_time: 6m30s
        alertname: PcadsCriticalAlert
        exp_alerts:
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080", kind: route.wrong_maneuver}
            exp_annotations:
              summary: "PCADS: route.wrong_maneuver alerts firing"
              description: "1 route.wrong_maneuver alerts raised or updated in 5 minutes: a vehicle is likely under attack. GET /api/v1/alerts?status=firing&kind=route.wrong_maneuver on the detector."
          - exp_labels: {severity: critical, job: detector, instance: "detector:8080", kind: integrity.command_mismatch}
            exp_annotations:
              summary: "PCADS: integrity.command_mismatch alerts firing"
              description: "2 integrity.command_mismatch alerts raised or updated in 5 minutes: a vehicle is likely under attack. GET /api/v1/alerts?status=firing&kind=integrity.command_mismatch on the detector."
      - eval_time: 6m30s
        alertname: PcadsWarningAlert
        exp_alerts:
          - exp_labels: {severity: warning, job: detector, instance: "detector:8080", kind: route.off_route}
            exp_annotations:
              summary: "PCADS: route.off_route alerts firing"
              description: "1 route.off_route alerts raised or updated in 5 minutes. GET /api/v1/alerts?status=firing&kind=route.off_route on the detector."
      - eval_time: 14m
        alertname: PcadsCriticalAlert
        exp_alerts: []
      - eval_time: 14m
        alertname: PcadsWarningAlert
        exp_alerts: []

  - name: an attack of the MITM, shorter than a scrape interval
    interval: 15s
    input_series:
      - series: 'tod_mitm_attack_active{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '0x3 1 0x30'  # active at 1m only
      - series: 'tod_mitm_commands_total{job="mitm-proxy", instance="mitm-proxy:8082", result="modified"}'
        values: '0x3 0+45x1 90x30'
      - series: 'tod_mitm_telemetry_total{job="mitm-proxy", instance="mitm-proxy:8082", result="rewritten"}'
        values: '0x35'
      - series: 'tod_mitm_spoofed_messages_total{job="mitm-proxy", instance="mitm-proxy:8082", kind="replay"}'
        values: '0x35'
    alert_rule_test:
      - eval_time: 45s
        alertname: PcadsMitmAttackActive
        exp_alerts: []
      - eval_time: 45s
        alertname: PcadsMitmTrafficModified
        exp_alerts: []
      - eval_time: 2m
        alertname: PcadsMitmAttackActive
        exp_alerts:
          - exp_labels: {severity: info, job: mitm-proxy, instance: "mitm-proxy:8082"}
            exp_annotations:
              summary: "An FDI attack of the MITM relay is running"
              description: "Up to 1 attacks inside their window in the last 2 minutes: the PCADS alerts that follow are expected (GET /api/v1/attacks on the mitm-proxy)."
      - eval_time: 2m
        alertname: PcadsMitmTrafficModified
        exp_alerts:
          - exp_labels: {severity: info, job: mitm-proxy, instance: "mitm-proxy:8082"}
            exp_annotations:
              summary: "The MITM relay modified 90 messages in 5 minutes"
              description: "Commands modified, telemetry rewritten or spoofed, context forged: an attack ran, however short."
      - eval_time: 4m
        alertname: PcadsMitmAttackActive
        exp_alerts: []
      - eval_time: 8m
        alertname: PcadsMitmTrafficModified
        exp_alerts: []

  # ---------------------------------------------------------------- the other services
  - name: internal errors of the relay and the simulators
    interval: 15s
    input_series:
      - series: 'up{job="mitm-proxy", instance="mitm-proxy:8082"}'
        values: '1x60'
      - series: 'up{job="vehicle-sim", instance="vehicle-sim:9101"}'
        values: '1x60'
      - series: 'up{job="operator-sim", instance="operator-sim:9102"}'
        values: '1x60'
      - series: 'tod_mitm_internal_errors_total{job="mitm-proxy", instance="mitm-proxy:8082", where="control"}'
        values: '_x23 1x36'  # the first error of its kind
      - series: 'tod_vehicle_sim_internal_errors_total{job="vehicle-sim", instance="vehicle-sim:9101", where="tick"}'
        values: '2x23 3x36'
      - series: 'tod_operator_sim_internal_errors_total{job="operator-sim", instance="operator-sim:9102", where="telemetry"}'
        values: '_x23 1x36'
    alert_rule_test:
      - eval_time: 5m
        alertname: PcadsServiceInternalErrors
        exp_alerts: []
      - eval_time: 6m30s
        alertname: PcadsServiceInternalErrors
        exp_alerts:
          - exp_labels: {severity: warning, job: mitm-proxy, instance: "mitm-proxy:8082", where: control}
            exp_annotations:
              summary: "mitm-proxy: internal errors in control"
              description: "1 unexpected exceptions in 5 minutes; the service's log has the first traceback of each cause."
          - exp_labels: {severity: warning, job: vehicle-sim, instance: "vehicle-sim:9101", where: tick}
            exp_annotations:
              summary: "vehicle-sim: internal errors in tick"
              description: "1 unexpected exceptions in 5 minutes; the service's log has the first traceback of each cause."
          - exp_labels: {severity: warning, job: operator-sim, instance: "operator-sim:9102", where: telemetry}
            exp_annotations:
              summary: "operator-sim: internal errors in telemetry"
              description: "1 unexpected exceptions in 5 minutes; the service's log has the first traceback of each cause."
      - eval_time: 13m
        alertname: PcadsServiceInternalErrors
        exp_alerts: []

  - name: vehicles in failsafe, held and brief
    interval: 15s
    input_series:
      - series: 'tod_vehicle_sim_failsafe_vehicles{job="vehicle-sim", instance="vehicle-sim:9101"}'
        values: '0 2x8 0x8'  # two vehicles from 15 s to 2m15s
    alert_rule_test:
      - eval_time: 30s  # not for 30 s yet
        alertname: PcadsVehicleFailsafe
        exp_alerts: []
      - eval_time: 1m30s
        alertname: PcadsVehicleFailsafe
        exp_alerts:
          - exp_labels: {severity: warning, job: vehicle-sim, instance: "vehicle-sim:9101"}
            exp_annotations:
              summary: "2 vehicles in command-timeout failsafe"
              description: "They received no command for their timeout and stopped: the operator link (operator-sim, mitm-proxy, zenohd) is broken for them."
      - eval_time: 3m
        alertname: PcadsVehicleFailsafe
        exp_alerts: []
