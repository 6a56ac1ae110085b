"""
The planners: functions ``plan(problem, cancel) -> PlanResult`` and their registry.

* :mod:`mpemda_ros.planners.mpemda`: the MPE-MDA variants ES1-3 and VS1-3 (one walk, and
  the batched walks of a sweep);
* :mod:`mpemda_ros.planners.apf`: the APF baselines APF1-4;
* :mod:`mpemda_ros.planners.registry`: the registry mechanism.

A planner returns a raw result (no metrics); the pipeline (:mod:`mpemda_ros.pipeline`)
evaluates it, and holds the table that registers every planner by name.
"""
