# mintrl alert rules (prometheus.yml and prometheus-local.yml load this file).
# `promtool check rules alerts.yml` checks them; `promtool test rules alerts_test.yml` shows when
# each fires on made-up series.
groups:
  - name: mintrl
    rules:
      # How many actors the learner should see: the most it saw during the last hour. To pin the
      # number instead (e.g. 10 actors), replace the expression by: vector(10)
      - record: mintrl:actors_expected
        expr: max(max_over_time(mintrl_actors_alive[1h]))

      - alert: MintrlNoTransitions
        expr: sum(increase(mintrl_transitions_received_total[1m])) == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "No transitions reached the learner for 2 minutes"
          description: "Actors are not sending (gone, paused by the update-to-data limit of a stuck learner, or cut off from the learner's Zenoh port)."

      - alert: MintrlNoTransitionsYet
        expr: max(up{job="mintrl-learner"}) == 1 unless on() count(mintrl_transitions_received_total)
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "The learner is up but has received no transition for 2 minutes"
          description: "No actor has connected, or no actor got a task (check --learner / --connect endpoints and the run name)."

      - alert: MintrlLearnerDown
        expr: up{job="mintrl-learner"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "The learner's /metrics does not answer ({{ $labels.instance }})"
          description: "Crashed and not restarted, or unreachable. A learner also exits when its run has finished (its env step budget reached): then this fires too, and is to be silenced."

      - alert: MintrlLearnerStalled
        expr: increase(mintrl_learner_updates_total[5m]) == 0 and mintrl_learner_updates_total > 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "The learner made no update for 5 minutes after it had started updating"
          description: "Either no fresh data arrives (see MintrlNoTransitions) or the update loop is stuck."

      - alert: MintrlActorsBelowExpected
        expr: max(mintrl_actors_alive) < on() mintrl:actors_expected
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "{{ $value }} actors alive, fewer than expected"
          description: "Fewer actors hold a liveliness token at the learner than during the last hour (see mintrl:actors_expected)."

      # each run's own series (joined with mintrl_run_info): a new run on the same target is
      # not compared with the previous run's best
      - alert: MintrlEvalSuccessDropped
        expr: >
          (mintrl_eval_mean_success * on(job, instance) group_left(run) mintrl_run_info)
          < max_over_time((mintrl_eval_mean_success
                           * on(job, instance) group_left(run) mintrl_run_info)[6h:1m]) - 0.2
        labels: {severity: warning}
        annotations:
          summary: "Mean eval success {{ $value | humanizePercentage }} dropped by more than 0.2 from its 6-hour best"

      - alert: MintrlMessagesRejected
        expr: sum by (reason) (increase(mintrl_messages_rejected_total[5m])) > 0
        labels: {severity: warning}
        annotations:
          summary: "The learner rejected messages ({{ $labels.reason }})"
          description: "A misconfigured or foreign actor sends invalid messages; they are dropped and counted."

      - alert: MintrlCheckpointFailing
        expr: sum(increase(mintrl_checkpoint_failures_total[15m])) > 0
        labels: {severity: critical}
        annotations:
          summary: "The learner could not write a checkpoint in the last 15 minutes"
          description: "Usually a full disk or a lost mount under runs/. The learner goes on and retries every minute with its earlier checkpoints kept, but what it learns is not saved until a checkpoint is written again."

      - alert: MintrlEvaluatorDown
        expr: up{job="mintrl-evaluator"} == 0
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "The evaluator's /metrics does not answer ({{ $labels.instance }})"
          description: "Crashed and not restarted, or unreachable: success rates and snapshots stop (MintrlEvalSuccessDropped then watches a frozen value). It also exits when its run has finished."

      - alert: MintrlEvaluationsStalled
        expr: >
          sum(increase(mintrl_evaluations_total[3h])) == 0
          and on() sum(increase(mintrl_learner_updates_total[3h])) > 0
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "No evaluation for 3 hours while the learner kept updating"
          description: "The evaluator is up but does not evaluate: params do not reach it, or one evaluation hangs. (An --eval-period longer than 3 hours of updates also fires this: raise the window.)"
