"""The grasp mechanics shared by the lab and the surrogate: the test objects and their placement."""
