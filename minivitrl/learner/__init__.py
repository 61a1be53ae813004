"""The learner's tools: the lessons' widgets and the update benchmark (lesson 09).
The exercises' checks are beside them, in minivitrl/checks/."""
