"""`gta-app eval`: episodes of the whole app on seeded simulated layouts, judged from the
simulator's truth (scenarios, judge, the scripted expert as a policy, runner, report)."""
