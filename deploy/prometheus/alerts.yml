# Prometheus alerting rules for mine-motion-prediction (load with `rule_files:` in prometheus.yml).
# The metrics are documented in docs/operations.md §Metrics and §Live accuracy.
groups:
  - name: mine-motion-prediction-accuracy
    rules:
      # Live minADE (rolling, last MMP_ACCURACY_WINDOW scored predictions) is well above the model's own offline
      # figure: the model does worse at this site than its evaluation said. Look at GET /v1/accuracy, the site's
      # map (is it current?) and the position feed; consider adapting the model (docs/your-mine.md).
      - alert: MmpAccuracyDrift
        expr: mmp_accuracy_drift_ratio{model="active"} > 1.5
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "Live minADE at site {{ $labels.site }} is {{ $value | printf \"%.2f\" }}x the model's offline figure"
          description: "mmp_accuracy_drift_ratio has stayed above 1.5 for 30 minutes. GET /v1/accuracy shows the live and offline figures."
      # Miss rate over the last hour (best mode more than 2 m off at 6 s).
      - alert: MmpLiveMissRateHigh
        expr: |
          sum by (site) (rate(mmp_live_misses_total{model="active"}[1h]))
            / sum by (site) (rate(mmp_live_scored_predictions_total{model="active"}[1h])) > 0.5
          and sum by (site) (increase(mmp_live_scored_predictions_total{model="active"}[1h])) > 100
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "More than half of the predictions at site {{ $labels.site }} miss by over 2 m at 6 s"
      # Realised paths leaving the drivable ground: the site's map is out of date (or positions are off).
      - alert: MmpVehiclesOffMap
        expr: |
          sum by (site) (rate(mmp_live_offroad_paths_total{model="active"}[1h]))
            / sum by (site) (rate(mmp_live_scored_predictions_total{model="active"}[1h])) > 0.05
        for: 1h
        labels:
          severity: info
        annotations:
          summary: "Vehicles at site {{ $labels.site }} drive where the map says there is no road; update the map"
      # Scoring cannot keep up, or the buffer is too small for the fleet.
      - alert: MmpAccuracyDropping
        expr: sum by (reason) (rate(mmp_accuracy_dropped_total{reason=~"queue_full|agent_limit"}[15m])) > 0
        for: 15m
        labels:
          severity: info
        annotations:
          summary: "Live accuracy drops predictions ({{ $labels.reason }}); raise MMP_ACCURACY_MAX_AGENTS or check CPU"
