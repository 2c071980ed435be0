"""The scripted expert: demonstrations from privileged simulator state and the BDDL goal
(`scripted.ScriptedExpert`), its skills, grasping and motion, and its per-task check."""
