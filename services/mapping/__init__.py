"""Pure mapping algorithms, shared by the world model and the fleet controller: the camera's
measurement model and view (camera), the item-track fusion, claims arbiter and coverage grid
(fusion), and the pose history a detection is placed with (history). A library, as services/nav
is: no bus, no asyncio, no rendering; the processes adapt bus messages to it."""
