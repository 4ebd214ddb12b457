"""The vehicle: Magic Formula tyres, presets and vehicle files, the double-track plant
(the CarSim stand-in), the bicycle model's parameters, open-loop manoeuvres and the
handling validation against published ranges."""
