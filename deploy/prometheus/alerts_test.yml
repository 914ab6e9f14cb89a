# promtool test rules alerts_test.yml  --  when each alert of alerts.yml fires.
rule_files:
  - alerts.yml
evaluation_interval: 15s
tests:
  # transitions flow for 5 minutes, then stop: MintrlNoTransitions fires 2 minutes later
  - interval: 15s
    input_series:
      - series: 'mintrl_transitions_received_total{job="mintrl-learner",instance="l:7460",task="reach-v3"}'
        values: '0+50x20 1000x20'
      - series: 'up{job="mintrl-learner",instance="l:7460"}'
        values: '1x40'
    alert_rule_test:
      - {eval_time: 5m, alertname: MintrlNoTransitions, exp_alerts: []}
      - {eval_time: 7m30s, alertname: MintrlNoTransitionsYet, exp_alerts: []}
      - eval_time: 7m30s
        alertname: MintrlNoTransitions
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "No transitions reached the learner for 2 minutes"
              description: "Actors are not sending (gone, paused by the update-to-data limit of a stuck learner, or cut off from the learner's Zenoh port)."

  # the learner is up, nobody ever sends
  - interval: 15s
    input_series:
      - series: 'up{job="mintrl-learner",instance="l:7460"}'
        values: '1x20'
    alert_rule_test:
      - {eval_time: 1m, alertname: MintrlNoTransitionsYet, exp_alerts: []}
      - eval_time: 3m
        alertname: MintrlNoTransitionsYet
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "The learner is up but has received no transition for 2 minutes"
              description: "No actor has connected, or no actor got a task (check --learner / --connect endpoints and the run name)."

  # updates run, then stop for good; the learner is down afterwards
  - interval: 1m
    input_series:
      - series: 'mintrl_learner_updates_total{job="mintrl-learner",instance="l:7460"}'
        values: '0 0 10 20 30 40 50 50 50 50 50 50 50 50'
      - series: 'up{job="mintrl-learner",instance="l:7460"}'
        values: '1x13 0 0 0'
    alert_rule_test:
      - {eval_time: 1m, alertname: MintrlLearnerStalled, exp_alerts: []}
      - {eval_time: 8m, alertname: MintrlLearnerStalled, exp_alerts: []}
      - eval_time: 12m
        alertname: MintrlLearnerStalled
        exp_alerts:
          - exp_labels: {severity: critical, job: mintrl-learner, instance: "l:7460"}
            exp_annotations:
              summary: "The learner made no update for 5 minutes after it had started updating"
              description: "Either no fresh data arrives (see MintrlNoTransitions) or the update loop is stuck."
      - {eval_time: 13m, alertname: MintrlLearnerDown, exp_alerts: []}
      - eval_time: 15m
        alertname: MintrlLearnerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: mintrl-learner, instance: "l:7460"}
            exp_annotations:
              summary: "The learner's /metrics does not answer (l:7460)"
              description: "Crashed and not restarted, or unreachable. A learner also exits when its run has finished (its env step budget reached): then this fires too, and is to be silenced."

  # ten actors, one of them goes away
  - interval: 1m
    input_series:
      - series: 'mintrl_actors_alive{job="mintrl-learner",instance="l:7460"}'
        values: '10x10 9x10'
    alert_rule_test:
      - {eval_time: 10m, alertname: MintrlActorsBelowExpected, exp_alerts: []}
      - eval_time: 14m
        alertname: MintrlActorsBelowExpected
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              summary: "9 actors alive, fewer than expected"
              description: "Fewer actors hold a liveliness token at the learner than during the last hour (see mintrl:actors_expected)."

  # mean success climbs to 0.8, then falls to 0.5
  - interval: 10m
    input_series:
      - series: 'mintrl_eval_mean_success{job="mintrl-evaluator",instance="e:7461"}'
        values: '0.2 0.5 0.8 0.75 0.5'
      - series: 'mintrl_run_info{job="mintrl-evaluator",instance="e:7461",run="a",role="evaluator"}'
        values: '1x4'
    alert_rule_test:
      - {eval_time: 30m, alertname: MintrlEvalSuccessDropped, exp_alerts: []}
      - eval_time: 40m
        alertname: MintrlEvalSuccessDropped
        exp_alerts:
          - exp_labels: {severity: warning, job: mintrl-evaluator, instance: "e:7461", run: a}
            exp_annotations:
              summary: "Mean eval success 50% dropped by more than 0.2 from its 6-hour best"

  # run a reaches 0.8; run b starts on the same target (mintrl experiment) at 0.1: not a drop
  - interval: 10m
    input_series:
      - series: 'mintrl_eval_mean_success{job="mintrl-evaluator",instance="e:7461"}'
        values: '0.5 0.8 0.1 0.2'
      - series: 'mintrl_run_info{job="mintrl-evaluator",instance="e:7461",run="a",role="evaluator"}'
        values: '1 1 _ _'
      - series: 'mintrl_run_info{job="mintrl-evaluator",instance="e:7461",run="b",role="evaluator"}'
        values: '_ _ 1 1'
    alert_rule_test:
      - {eval_time: 20m, alertname: MintrlEvalSuccessDropped, exp_alerts: []}
      - {eval_time: 30m, alertname: MintrlEvalSuccessDropped, exp_alerts: []}

  # a burst of rejected messages
  - interval: 1m
    input_series:
      - series: 'mintrl_messages_rejected_total{job="mintrl-learner",instance="l:7460",reason="shape"}'
        values: '0 0 0 5 5 5 5 5 5 5 5'
    alert_rule_test:
      - {eval_time: 2m, alertname: MintrlMessagesRejected, exp_alerts: []}
      - eval_time: 4m
        alertname: MintrlMessagesRejected
        exp_alerts:
          - exp_labels: {severity: warning, reason: shape}
            exp_annotations:
              summary: "The learner rejected messages (shape)"
              description: "A misconfigured or foreign actor sends invalid messages; they are dropped and counted."
      - {eval_time: 10m, alertname: MintrlMessagesRejected, exp_alerts: []}

  # a periodic checkpoint fails once (a full disk): it fires, and stops 15 minutes later
  - interval: 1m
    input_series:
      - series: 'mintrl_checkpoint_failures_total{job="mintrl-learner",instance="l:7460"}'
        values: '0 0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - {eval_time: 2m, alertname: MintrlCheckpointFailing, exp_alerts: []}
      - eval_time: 4m
        alertname: MintrlCheckpointFailing
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "The learner could not write a checkpoint in the last 15 minutes"
              description: "Usually a full disk or a lost mount under runs/. The learner goes on and retries every minute with its earlier checkpoints kept, but what it learns is not saved until a checkpoint is written again."
      - {eval_time: 20m, alertname: MintrlCheckpointFailing, exp_alerts: []}

  # the evaluator's target goes down: MintrlEvaluatorDown fires 2 minutes later
  - interval: 1m
    input_series:
      - series: 'up{job="mintrl-evaluator",instance="e:7461"}'
        values: '1 1 1 0 0 0 0 0'
    alert_rule_test:
      - {eval_time: 4m, alertname: MintrlEvaluatorDown, exp_alerts: []}
      - eval_time: 6m
        alertname: MintrlEvaluatorDown
        exp_alerts:
          - exp_labels: {severity: warning, job: mintrl-evaluator, instance: "e:7461"}
            exp_annotations:
              summary: "The evaluator's /metrics does not answer (e:7461)"
              description: "Crashed and not restarted, or unreachable: success rates and snapshots stop (MintrlEvalSuccessDropped then watches a frozen value). It also exits when its run has finished."

  # evaluations every 30 minutes, then none while the learner updates on; after the learner
  # stops too, it clears
  - interval: 10m
    input_series:
      - series: 'mintrl_evaluations_total{job="mintrl-evaluator",instance="e:7461"}'
        values: '0 0 0 1 1 1 2 2 2 3x60'
      - series: 'mintrl_learner_updates_total{job="mintrl-learner",instance="l:7460"}'
        values: '0+6000x30 180000x40'
    alert_rule_test:
      - {eval_time: 3h, alertname: MintrlEvaluationsStalled, exp_alerts: []}
      - eval_time: 4h40m
        alertname: MintrlEvaluationsStalled
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              summary: "No evaluation for 3 hours while the learner kept updating"
              description: "The evaluator is up but does not evaluate: params do not reach it, or one evaluation hangs. (An --eval-period longer than 3 hours of updates also fires this: raise the window.)"
      - {eval_time: 8h20m, alertname: MintrlEvaluationsStalled, exp_alerts: []}
