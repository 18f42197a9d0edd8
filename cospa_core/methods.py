"""The methods by name, and what each needs: the one list that training, the CLI and the policy
node share."""

BASELINES = ('vrnn', 'borel', 'contrabar')  # the paper's alternatives (cospa_core.baselines)
WITHIN_EPISODE = ('borel', 'contrabar')     # their input is a belief over the episode played
METHODS = ('cospa', 'blind', 'oracle', 'noisy_oracle', *BASELINES)
NEEDS_Z = ('oracle', 'noisy_oracle')        # they read the true z, which only simulation has
CLOSED_LOOP = ('cospa', *BASELINES)         # their input comes from their own episodes
