"""The learning method: TTD(lambda, m), the Q-biased GA, the steady vector, the learners."""
