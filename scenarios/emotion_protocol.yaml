# The seed's emotion experiment (Supp. Fig. 24b) with 13 synthetic participants:
# per participant nine trials (three positive, three neutral, three negative
# emotion-evoking videos, in random order), each with three different
# gestures of 20 s and a 30 s rest. Every emotion's nine gesture slots hold all
# eight gestures. The 2-min video and the SAM questionnaire leave the pad idle
# and are left out (set video: 120 and questionnaire: 30 to keep them).
#
# About 3 h of signal: `bioai2d simulate ... --participants 2` for a shorter take,
# or the native recording format for the whole of it (CSV is ~30 MB a minute).
version: 1
name: emotion_protocol
seed: 2024
participants:
  count: 13
  spread: {speed: 0.2, force: 0.2, rhythm: 0.12, irregularity: 0.25}
session:
  - rest: 1.0
  - protocol: emotion_experiment
    participants: all
    trials_per_emotion: 3
    gestures_per_trial: 3
    gesture_duration: 20
    gap: 2
    rest: 30
