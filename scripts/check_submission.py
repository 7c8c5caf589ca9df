"""Checks that a submission file is accepted by the official av2 API.

Usage: python3 scripts/check_submission.py sub.parquet
Needs: pip install av2 --no-deps && pip install numpy pandas pyarrow universal_pathlib
"""
import sys

from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

submission = ChallengeSubmission.from_parquet(sys.argv[1])
for scenario_id, (probabilities, tracks) in submission.predictions.items():
    shapes = {track: trajectories.shape for track, trajectories in tracks.items()}
    print(scenario_id, "probabilities", probabilities.round(4).tolist(), "trajectories", shapes)
print(f"accepted: {len(submission.predictions)} scenarios")
