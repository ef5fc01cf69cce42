"""diffsusp: a differentiable simulator of hydraulic suspensions of heavy transport vehicles."""
