source:
	plugin: scenario
