"""Small pieces shared by the continuous-task learners (cost-aware SB3 vector env, files)."""
