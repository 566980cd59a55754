# Three decisions, each a sure +1 or a 50/50 gamble of +5 / -15 (expected -5).
id: d2t2/Gambling-v0
kwargs:
  steps: 3
  state: choice
