"""The simulated scene: robosuite environment, objects, robots, tasks and their success predicates, scripted experts, instructions."""
