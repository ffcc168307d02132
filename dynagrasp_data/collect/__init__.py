"""DynaGrasp-1600 collection: scripted experts, teleop, LeRobot dataset recording."""
