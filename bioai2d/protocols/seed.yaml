# The seed's emotion experiment (Supp. Fig. 24b), for `bioai2d collect`.
#
# Nine trials in random order, one per emotion-evoking video (videos 1-3
# positive, 4-6 neutral, 7-9 negative). In each: a hint with the trial's
# gestures, the 2-min video, the SAM questionnaire (Supp. Fig. 34: valence and
# arousal, 1-9), three different gestures of 20 s each, a 30 s rest. Each
# emotion's nine gesture slots hold all eight gestures once plus one more.
# bioai2d does not play the videos: it says which one to play, and counts
# its length down. Rename them to your own files' names under `videos`.
version: 1
name: seed
seed: 2024              # the trial order is drawn from (seed, participant id)
trials_per_emotion: 3
gestures_per_trial: 3
gesture_duration: 20    # s
countdown: 3            # "3, 2, 1, go" before each gesture (s)
rest: 30                # s, after each trial
video: 120              # s; 0: no video step
videos:
  positive: [video 1, video 2, video 3]
  neutral: [video 4, video 5, video 6]
  negative: [video 7, video 8, video 9]
sam: after_video        # after_video (as the seed), after_trial or none
