"""Closed-loop log-playback simulator: the ego follows a policy through the shared bicycle model,
every other agent replays its log. Shared by difficulty labelling, training and evaluation."""
