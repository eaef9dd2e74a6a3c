"""The 21-D task-space action of eq. (action): wrist position (3), wrist rotation in the 6-D encoding (6)
and four fingertip positions in the wrist frame (4 x 3). Its own module because both the controller that
turns it into joint targets and the residual that corrects it read the layout."""

ACTION_DIM = 21
WRIST_POS, WRIST_ROT6D, TIPS = slice(0, 3), slice(3, 9), slice(9, 21)
