"""Table 1's objects and trial count (paper Sec. "Physical platform and policy execution"): six seen and
five unseen objects, ten trials per object per policy. Kept free of heavy imports (the CLI reads it)."""

TABLE1_SEEN = ["021_bleach_cleanser", "006_mustard_bottle", "035_power_drill", "010_potted_meat_can",
               "005_tomato_soup_can", "008_pudding_box"]
TABLE1_UNSEEN = ["maxwell_coffee_can", "brown_salt_box", "plastic_wine_cup", "blue_mug", "pringles_bottle"]
TRIALS_PER_OBJECT = 10
