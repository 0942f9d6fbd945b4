"""Static part of docs/DATA.md: how the loader turns the files into recordings and scenes."""

NOTES = """## How the loader works (`diffusearch.data`)

**Reading.** `load_file(path)` reads one CommonRoad 2020a file (`.xml` or `.xml.gz`, gzip
detected by its magic bytes) with commonroad-io 2024.3. A file is rejected with
`ScenarioFormatError(path, reason)` when its gzip stream or XML is truncated, its
`commonRoadVersion` is not `2020a`, commonroad-io cannot parse it, an obstacle state holds
NaN/inf, or it has no dynamic obstacle with a trajectory (nothing to replay). `load_recordings()`
skips such files, lists them in `LoadResult.failures` (and `LoadResult.summary()`), and goes
on; `load_scenes()` also warns (`UserWarning`) naming each skipped file and the reason. A data
folder (or a requested dataset folder) that is missing or holds no `.xml` / `.xml.gz` file is a
`FileNotFoundError` naming it.

**Map.** Each lanelet becomes a `Lane`: centre line = mean of the left and right boundaries;
successors / predecessors as in the file; `adjacent_left/right` only for same-direction
neighbours; speed limit = the lanelet's MAX_SPEED sign (value in m/s) if present, else a
per-dataset default (highD, exiD: 130 km/h = 36.1 m/s, the German motorway advisory speed;
SinD: 50 km/h = 13.9 m/s, urban); `in_intersection` = the lanelet is a successor (right,
straight or left) of an intersection incoming. The drivable area is the union of the lanelet
polygons, each grown by 2 cm so that neighbouring lanelets merge without slivers. SinD's
traffic lights are not represented in `Map`.

**Agents.** Types: car/taxi/priority vehicle/unknown -> CAR, truck -> TRUCK, bus -> BUS,
motorcycle, bicycle, pedestrian as such. Circle shapes (SinD pedestrians) become square boxes
of side 2 r (0.7 m). Recorded speeds slightly below zero (> -0.5 m/s) are set to 0.

**Time base.** For every file, the step is measured as median(|p[k+1] - p[k]| / mean(v[k],
v[k+1])) over obstacles faster than 2 m/s and snapped to the nearest common camera step
(within 3 %); a file with too few moving obstacles takes its recording's majority step.
Tracks are resampled to 10 Hz: positions by cubic Hermite interpolation with the recorded
velocity vectors as tangents (the finite difference where the two disagree), speed linearly,
heading linearly along the shortest angle; `Tracks.vx, vy` are the derivative of the
interpolated path. What was done is written into `Recording.notes`.

**Stitching.** Windows of one recording (`<recording>_<map no.><first frame>_T-<last frame>`)
are sorted by their first frame and placed on one clock: window k+1 starts where window k
ends plus the seam gap measured from the moving obstacles present at both ends (distance /
speed; outliers beyond one step ignored), or at its first frame x step when the windows are not
consecutive. Samples are then joined by obstacle id, and a track is split (new id = id + s x
10^7) where two consecutive samples are implausible: a jump farther than 1.2 x speed x gap +
3 m, a size or type change, or a gap longer than 1.6 steps (missing window). highD carriageways
(`Lower`/`Upper`) stay separate recordings (separate lanelet networks).

**Scenes.** `draw_scenes(recording)` / `load_scenes(split, datasets, max_scenes, ...)`: the ego is
a recorded car, truck or bus observed without a break for 2 s history + 8 s future (101 steps);
starts every 5 s along its track; starts where the ego moves less than 5 m over those 10 s
(parked vehicles, long red lights) are dropped (`min_travel_m=0` keeps them). The planning-
problem vehicle of the files is never used. The ego's own track is not in `Scene.agents`;
agents are kept if they come within 80 m of the ego at some step of the window. The time axis
runs from current - 20 to current + 230 steps (cut at the recording end), so a 15 s closed
loop with an 8 s horizon fits where the recording allows; the ego is valid where it was
recorded. Route = the lanes the recorded path is map-matched to (every 0.5 s the lanes containing
the point with a centre-line direction within 90 deg of the heading are candidates; a Viterbi
decoder picks the sequence minimising heading error plus a transition cost that is low along
successors / same-direction neighbours and high for jumps), extended 200 m ahead along the
straightest successor. `Scene.vehicle =
VehicleParams.from_box(length, width)` of the ego; `Scene.name = <recording>/ego<id>/t<step>`.
`max_scenes` draws uniformly over all eligible (ego, start) pairs with `seed`.

**Splits.** By drone recording (both highD carriageways of one recording on one side): within a
dataset the recordings are ranked by sha1("diffusearch-split-v1/" + key) and the first
ceil(n/4) are `val`: highD location B recording 1, SinD 8111 and 834, and exiD's single
recording (so exiD is validation-only). `split_of(recording_id)` implements the rule.

**Cache.** `$DIFFUSEARCH_CACHE` or `~/.cache/diffusearch`, one folder per recording keyed by the
loader version and, per file, its path relative to the data folder (dataset folder + file
name), the dataset that path names and the sha1 of its content (a renamed file, or one moved to
another dataset folder, misses; the whole data folder moved elsewhere still hits); tracks and
lane polylines as `.npz` (no pickle), metadata and notes as `.json`, the drivable area as WKB.
Failures are cached too.

**Memory.** Recordings are held packed (one run of samples per track,
`diffusearch.data.packed.PackedTracks`, `LoadResult.packed`); `LoadResult.recordings[i]`
builds the dense `[N, T]` `Recording` on access (hundreds of MB for a 20-minute highD
recording). A scene with the default 230-step future holds about 12 agents x 251 steps.
"""
