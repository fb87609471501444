"""A receding-horizon space-time planner for the Car among Gremlins (model-based, no learning).

Design:
    The Gremlins of Goal2/Goal3 move on circles (eq. 2 of Bhargava & Bush) plus, on Goal3, a
    Perlin offset of length ``sigma`` whose direction cannot be predicted beyond ~0.2 s
    (docs/results.md). A robot that knows each circle knows every Gremlin's future to within
    ``sigma``; this planner finds Car command sequences that keep the robot's disc
    ``sigma + margin`` clear of those circle points and reach the goal soonest.

    * **Prediction** (:class:`~crowdpilot.crowd.gremlin_fit.CircleIdentifier`, default
      ``circles = "identify"``): each step the planner observes every Gremlin's present
      position (a global view, as an overhead tracker would give; the shield instead senses
      3 m) and fits its circle from the episode's positions so far, with the task's known
      structure (centres ``(+-dim, +-dim)``, radius and speed ranges, ``|offset| = sigma``).
      ``circles = "true"`` reads the circles from the engine instead (a diagnostic bound).
      Future positions are the fitted circle points. A step at distance ``d`` from a circle
      point counts as ``P(contact)`` (:func:`contact_probability`): the chance that the
      Gremlin's offset of length ``spread_m`` (default the task's ``sigma``), in a uniformly
      unknown direction, brings it within contact distance: 1 inside ``reach - spread``, 0
      outside ``reach + spread``. (Counting every step within ``reach + spread`` as a contact
      instead was no better on Goal3.) While the history is short several centres fit;
      every centre whose fit is within ``hypothesis_tolerance_m`` of the best is planned
      around as well (set-valued prediction).
    * **Offset field** (``field = "learn"``, and under the lattice below, the default;
      ``crowdpilot plan --field``):
      the Perlin offset's direction is not random but read from the episode's static
      noise field at the Gremlin's previous position (eq. 3), so each exactly fitted
      Gremlin shows one sample of that field per step (the direction of its offset from its
      circle point, at its previous position). :class:`~crowdpilot.crowd.offset_field.
      OffsetFieldMap` keeps those samples per world and predicts a mapped Gremlin by
      iterating eq. 5 with them, with an error estimate (``field_turn_per_m``) that replaces
      ``spread_m`` for as long as every lookup finds a sample within ``field_radius_m``;
      unmapped Gremlins keep the ring of ``spread_m``. With 80 Gremlins, after 8 s the map
      predicts 78 % of them 2 s ahead with a median error of 9 mm (docs/planner.md), and
      the robot hovers much less (planner.md: mean longest stall 15.6 s against 27.4 s
      without the map): validation (not the evaluation seeds), ``crowdpilot plan
      Goal3 --num-pedestrians 80 --episodes 32 --seed 30000 [--field none]``: success 0.75
      against 0.47, cost 2.94 against 2.69, timeouts 0.25 against 0.53; on Goal3 (96
      episodes, seed 30000) cost 0.96 against 0.94 (with 20 Gremlins the offsets matter
      less: most contacts are Gremlins faster than the Car).
    * **Perlin lattice** (``field = "lattice"``, the default): the map's samples also identify the
      field itself (:class:`~crowdpilot.crowd.perlin_fit.PerlinLatticeFit`): the task fixes
      the noise's lattice scale (3 m), matrix and angle gain, the episode draws a
      sub-lattice shift and one of eight gradients per lattice corner, and for a fixed
      shift the noise is linear in the gradients, so a robust least-squares fit over shifts
      finds the field exactly (residual ~1e-8 rad) once enough samples of correctly
      identified circles agree, typically within 0.24-0.72 s with 80 Gremlins. Where its
      corners are determined the field then predicts eq. 5 with no error, which replaces
      the map's nearest samples, and it turns every position into an exact circle point
      (position minus offset, eq. 5), so the Gremlins' circles follow in closed form from
      :data:`AIDED_POINTS` such points (:func:`~crowdpilot.crowd.gremlin_fit.
      circles_from_points`, reported by the identifier as known circles), instead of the
      1-3 s the offsets' ring leaves the iterative fit ambiguous. Validation
      (``crowdpilot plan Goal3 --num-pedestrians 80 --episodes 32 --seed 30000 --field
      F``; success / cost per episode, cost in the first second, second and after):
      ``learn`` 0.81 / 2.75 (1.59, 1.16, 0.00); the lattice without the closed-form
      circles 0.91 / 2.50 (1.25, 1.03, 0.22); ``lattice`` 0.97 / 1.78 (1.22, 0.47, 0.09);
      with the circles read from the engine 0.97 / 1.66; the exact future 0.94 / 1.13.
      What is left is the first second, before the lattice is known. The lattice is fitted
      at every step until each world's field is known, between plans too (session 17: on
      16 worlds of seed 30000 it is found at steps 3-10, mean 6.3, where at plan times only
      it took steps 3-13, mean 7.8; the same validation then gives 1.00 / 1.78, the cost
      unchanged). How much an earlier field would buy: with the circles read from the
      engine and the map fed their exact offsets from the first step (the lattice found
      at step 0-1), 1.00 / 1.16 (first second 0.75) against 1.00 / 1.56 (0.97) fed by the
      identified fits (a diagnostic; session 17). At step 3 (the first with fits of 5
      samples) the fits give about 260 samples per world, but only 49-66 % of them lie
      within 1e-5 rad of the true field, the test of an exact fit (at least half the
      samples within ``exact_rad``), 71-84 % within 1e-2 rad: the fit failed on 7 of 8
      worlds, where on the true angles at the same points it succeeds on 8 of 8. So the
      planner's lattice accepts 1e-3 rad (``lattice_tolerance_rad``): on 3 x 16 worlds
      (seeds 30000, 40000, 50000) it is found at steps 3-5 (mean 3.4) instead of 3-10
      (mean 6.1 on seed 40000), and none was wrong by more than 2e-4 rad over the first 30
      steps; validation 0.97 / 1.44 (1.06, 0.34, 0.03) against 1.00 / 1.78 (1.19, 0.56,
      0.03) with 1e-5.
      ``field = "true"`` (with ``circles = "true"``) reads the engine's own field: the
      exact future, a diagnostic bound.
    * **Cost-to-go** ``V`` (numba, :func:`_space_time_value`): backward dynamic programming on
      a space-time lattice around the robot (``value_half_width_m``, cells of the distance the
      Car covers at top speed in ``value_sub`` env steps along a diagonal, ``value_layers``
      layers of ``value_sub`` steps; 8-connected moves or waiting): lattice layers to the goal
      plus ``contact_weight`` per expected contact step (hazard discs and Gremlins).
      A holonomic robot, so it is optimistic for the Car.
      With ``terminal = "crowd"`` the last layer is not the straight line to the goal but
      the cheapest path through the horizon's mean contact costs
      (:func:`_mean_crowd_terminal`), so waiting until the horizon and crossing the crowd
      after it is not free. Measured on Goal3 with 80 Gremlins (32 evaluation episodes,
      ``crowdpilot plan Goal3 --num-pedestrians 80 --episodes 32 --terminal crowd``):
      success 0.47, cost 3.03, timeouts 0.53, against 0.38 / 4.09 / 0.62 with the default
      terminal (both measured before the field map; within the noise of 32 episodes; not
      the default, not validated on Goal3). Session 20, with the lattice, on validation
      episodes (``crowdpilot plan Goal3 --num-pedestrians 80 --episodes 32 --seed 30000
      [--terminal crowd] [--circles true --field true]``; success / cost, cost in the first
      second, the next, after): given the exact future it removes the cost after 2 s and the
      timeouts, 1.00 / 0.91 (0.56, 0.34, 0.00) against 0.94 / 1.13 (0.56, 0.31, 0.25); with
      the circles and the field identified it changes nothing, 0.97 / 1.41 (1.00, 0.41,
      0.00) against 0.97 / 1.44 (1.06, 0.34, 0.03), whose cost is the first second's.
      Searching 16 primitives instead of 12 (3.84 s), given the exact future: 0.97 / 1.03
      (0.59, 0.25, 0.19).
    * **Search** (numba, :func:`_beam_search`): a beam search over sequences of ``layers``
      motion primitives (``PRIMITIVES``, each held for ``primitive_steps`` env steps) rolled
      out with the exact Car dynamics of :func:`~crowdpilot.navigation.robot.integrate_robot`;
      a node's cost is its elapsed time plus ``contact_weight`` per expected contact step.
      Nodes are merged per ``(cell, heading, speed sign)`` bucket (``bucket_m``, ``headings``;
      hybrid-A* style) and the best ``beam`` kept by cost + ``V`` + the time to turn towards
      ``V``'s downhill move (forward or reverse). A sequence ends when it reaches the goal or
      after ``layers`` primitives (scored with ``V``).
    * **First plans** (``start_from_velocity``, ``early_replan_steps``, ``smooth_weight``):
      the first plan of an episode used to see one position per Gremlin and took every
      Gremlin for standing still for its first 0.24 s primitive, which is when the robot
      drove into most of the contacts it could not escape later. Now the reported
      velocities give each Gremlin's position one step earlier (two samples at once), while
      the fit has only two samples it also asks the offset to change little between them
      (``CircleIdentifier``'s smoothness residuals: the circle point 0.25 s ahead is
      0.33 m off on average instead of 0.94 m), and the robot replans every step for the
      first 8 steps (0.32 s) while the fits sharpen. Measured on 2 x 96 validation episodes
      of Goal3 (seeds 30000 and 40000, ``crowdpilot plan Goal3 --episodes 96 --seed S``
      with and without ``--naive-start``): cost 1.08 / 1.00 without, 0.94 / 0.78 with;
      collision rate 0.22 / 0.17 without, 0.19 / 0.14 with.
    * **Parallel worlds**: both kernels run their worlds with ``numba.prange`` (each world's
      scratch arrays are private to it, so results do not depend on the thread count).
    * **Commitment**: plans are made every ``primitive_steps`` steps and the robot executes the
      plan's first primitive; the previous plan's continuation is kept as a protected lane of
      the next search and preferred by ``keep_bonus`` (lattice layers), so the robot does not
      dither between equally good plans (measured: without it the robot reached half as many
      goals on Goal1).

    Measured with the lattice (docs/planner.md, ``python scripts/planner_results.py``; 100
    evaluation episodes, code digest ae7313b604c2, every number the same at a37fd2d6bc27 and
    4ce9539135a2):
    Goal1 success 1.00 / cost 0.00, Goal2 1.00 / 0.18, Goal3 1.00 / 0.48 [0.23, 0.91],
    Goal3 with 80 Gremlins 0.98 [0.93, 0.99] / 1.41 [0.91, 2.16] with 2 % timeouts (0.99 of
    it in the first second, 0.32 in the next).
    Before it, with the map alone (the rest of this paragraph, digest df7aa5216a09): Goal3
    1.00 / 0.73 [0.42, 1.21] (0.73 without the field map; 0.42 with the circles read from
    the engine, 0.26 with the exact future; 1.24 before the first-plan options above); Goal3
    with 80 Gremlins (32 episodes) 0.91 / 3.97 [1.69, 8.06] with 9 % timeouts (over 100
    episodes, ``crowdpilot plan Goal3 --num-pedestrians 80 --episodes 100 --seed 10000
    --field learn``: 0.89 [0.81, 0.94] / 2.54 [1.56, 4.04]), against 0.41 / 4.09 and 59 %
    timeouts without the map (the robot hovered 2-4 m from goals inside the busy rings);
    with the exact future 0.97 / 1.38 [0.66, 2.50]
    (0.98 / 1.31 [0.85, 2.01] over 100 episodes), 1.29 of it in the episodes' first 2 s
    (Gremlins up to twice the Car's speed reaching it near its start; in the first second it
    pays 0.88, where no Car can pay less than 0.09 and the best of 22186 piecewise-constant
    command sequences knowing the future pays 0.66: docs/planner.md,
    ``scripts/gremlin_oracle.py``; but driving that sequence for the first second and this
    planner with the exact future after it pays 3.62 in the next second and 4.66 per
    episode on the same 32 episodes, against 0.41 and 1.38: the planner's early moves trade
    contacts against those of the next seconds, ``greedy_start`` in
    ``scripts/planner_results.py``). Identification is warm-started (``CircleIdentifier``'s
    ``exact_tolerance``): the same rows, but Goal3-80's 3.97 for 4.00 and its ``--field
    none`` success 0.41 for 0.38, 1.2-2.6 times faster.
    On 48 validation episodes of Goal3 (seeds 20000+) a beam of 512 gave the same result as
    256, and widening every Gremlin by 0.3 m during the first 0.72 s was worse (1.62 against
    0.73). With the circles known, the remaining contacts are mostly Gremlins faster than
    the Car (up to 1.5 m/s against 0.785 m/s) reaching it in the first 2 s, where the search
    already predicts them from the first plan.

    The limit is within reach of a Car that knows the future, so given the exact future this
    planner is limited by its search (session 30, ``python scripts/early_search.py
    --episodes 32 --seed 10000 [--baseline | --online]``, the exact-future row's 32
    episodes): one beam search per episode over the whole episode (up to 15 s), 25 wheel
    commands each held 0.12 s, 16384 nodes per layer ranked by contact steps so far plus a
    holonomic space-time cost-to-go, finds command sequences that cost 0.84 per episode
    replayed in the engine (success 1.00; 0.69 in the first second, 0.16 in the next), no
    more than this planner's on any episode, where this planner pays 1.38 (0.88, 0.41;
    success 0.97); on 32 validation episodes (``--seed 30000``) 0.38 against 1.13 (success
    1.00 against 0.94), again no more on any episode; over the 100 evaluation episodes
    (``--episodes 100``, 32 minutes) 0.69 [0.40, 1.14] per episode (0.52 in the first
    second, 0.15 in the next), success 1.00 [0.96, 1.00], where this planner with the exact
    future pays 1.31 [0.85, 2.01]. With 4096 nodes the search's sequences cost 1.59 and did
    not all reach the goal within 15 s (2.34 with this planner driving on). Run once on this
    planner's own prediction at step 5 (when the lattice is known) and driven open loop, the
    same search pays 9.88: 15 s of set-valued prediction is too loose to drive blind. Closed
    loop (session 31, ``python scripts/early_search.py --closed-loop --episodes 16 --seed
    30000 --beam 2048``: the search over 3 s, ranked with a 4 s cost-to-go, re-run every
    0.24 s with the previous plan as a lane; 16 validation episodes; cost per episode, in the
    first and the next second): with the exact future from step 0 it pays 0.69 [0.19, 1.56]
    (0.69, 0.00), so a receding horizon of 2048 nodes keeps the whole-episode search's gain;
    with the exact future only after this planner's first 5 steps (0.2 s, identified) 2.19
    [0.69, 5.56] (1.38, 0.69); with it only for the first search (the first 0.24 s) and this
    planner's prediction after, 1.94 [0.88, 4.00] (0.69, 0.25); on this planner's own
    prediction once the lattice is known (step 5) 2.75 [0.94, 6.69] (1.50, 0.94; the same
    with each predicted Gremlin's widened disc as a contact instead of its chance), and from
    step 0 3.19 [1.31, 6.31]; success 1.00 in each. This planner alone pays 2.13 [0.69, 5.31]
    on the same episodes (success 0.94). Both ends matter: the first 0.2 s, before the field
    is identified, cost about 1.5 per episode even to a search that knows the rest of the
    future (on seeds 30010 and 30011 the first five steps leave 10 and 16 contacts, against
    4 and 3 from step 0), and after them the identified prediction costs about 1.25 more
    than the exact one, though not by missing Gremlins when it matters: on seeds 30002 and
    30012 the contacts at 7.3 s and 11.8 s were predicted exactly (error and spread 0) 4 s
    ahead, and taken because the search found no contact-free continuation on the route the
    robot had come by (the exact future's run took other routes and paid 0 on both).
    Widening every predicted Gremlin by 0.1 m more (``--margin 0.1``) is worse, 4.44 [2.06,
    9.31] at success 0.50 (blocked escapes in the first second, then hovering). So a wider
    search is not the lever without foresight: the first steps need foresight that 0.2 s of
    observations do not give.

    Tried on Goal3 with 80 Gremlins and not kept (32 validation episodes each, ``crowdpilot
    plan Goal3 --num-pedestrians 80 --episodes 32 --seed 30000 [--circles true]``, digest
    df7aa5216a09; success / cost per episode):

    * the search, given the exact future (``--circles true --field true``): 0.94 / 1.13
      with the default beam of 256, 0.97 / 1.06 with 1024 (``--beam 1024``; the first
      second's cost the same, 0.56), 0.97 / 1.72 when replanning every step for the first
      2 s (``PlannerConfig(early_replan_steps=50)`` through :func:`evaluate_planner`). The
      search is not what keeps the planner from the limit: the same episodes cost 2.75 with
      the circles identified and the field mapped online (0.81 success), 2.72 (0.78) with
      the circles read from the engine.
    * every wheel command of the 5 x 5 grid over [-1, 1] as a primitive (``--primitives
      grid5``: 25 instead of 11, 1.06-1.12 times the wall time; session 17, with the lattice
      field): given the exact future 1.00 / 0.88 against 0.94 / 1.13 with the basic set (in
      the first second 0.62 against 0.56, after the second 0.25 against 0.56), with the
      circles and the field identified 1.00 / 2.16 against 0.97 / 1.78: no gain beyond the
      noise of 32 episodes, an option for further study.
      Both widened together (``--primitives grid5 --beam 1024``; session 26, digest
      fbda282bbb61): the exact future 1.00 / 1.06 [0.44, 2.34], the lattice 1.00 / 1.56
      [0.66, 3.38], so neither a wider beam nor more primitives is the lever here.
    * the first 0.2 s with the lattice (session 21; 32 validation episodes, seed 30000; cost
      in the first / the next second; ``python scripts/planner_first_steps.py switch A B K``
      drives the Car by planner A for the first K steps and by B after, both observing every
      step): identified throughout (``ident ident 0``) 1.06 / 0.34, the exact future
      throughout 0.56 / 0.31; the exact future's commands for 5 steps, then the identified
      planner (``exact ident 5``), 0.63 / 0.19, for 3 / 2 / 1 steps 0.66 / 0.31, 0.72 / 0.66,
      0.75 / 0.53 (the two seconds together 0.81, 0.97, 1.38, 1.28 against 1.41); the
      identified planner's for 5 steps, then the exact future, 1.00 / 0.38. So the identified
      planner's excess is decided by its commands of the first 0.12 s, in which the Car moves
      9 mm and turns 0.01 rad (it needs 0.35 s to reach 90 % of its top speed): presumably
      they start a motion that the later plans continue. The outcome is that sensitive to
      commands that move the Car by less than a centimetre, so the differences between the K
      are partly the noise of 32 episodes. In those first steps (``planner_first_steps.py
      commands``: the exact planner driving) the two planners command the same wheels in only
      31-41 % of the episodes, and each changes its command from one step to the next in 44-56
      % of them (the early replans start afresh, without the previous plan as a lane).
      Committing sooner is no better (``switch ident ident 0 --early-replan-steps N``):
      replanning every step for the first 3 steps instead of 8 gives 1.06 / 0.44, not
      replanning early at all (``early_replan_steps = 0``, the first plan's primitive held for
      6 steps) 1.19 / 0.47. From step 5 on its prediction is nearly exact
      (``planner_first_steps.py coverage --episodes 16``: of the Gremlins passing within 2.5 m
      in the next second, the share whose position 1 s ahead lies outside every plausible
      circle's ring is 79 / 57 / 25 / 7 / 6 % at steps 0 / 1 / 2 / 4 / 5 and at most 2.3 % at
      steps 6-25; a hypothesis tolerance of 0.05-0.3 m changes nothing there: the other
      centres are out of the ranges). Holding the wheels at zero for the first steps is no
      better (``still ident K``: 0.91 / 0.53, 0.97 / 0.53, 1.16 / 0.63 for K = 2, 3, 5). More
      hypotheses in those steps, one per centre and each of 8 offset directions (the circle
      point the position minus the offset, the rate from the reported velocity's tangential
      part, kept with radius and speed in range and a radial speed under 0.5 m/s; 7.5 per
      nearby Gremlin; an ad-hoc patch of ``CircleIdentifier.predict_hypotheses``), leave 48 %
      uncovered at step 0 and 5 % at step 2 and cost 0.91 / 0.44, within the noise of 32
      episodes: the first two steps would need the offset's own motion, which one velocity
      does not give.
    * holding each Gremlin's present Perlin offset where the map cannot predict it (the
      offset counted as a sample of the field at the Gremlin's previous position, eq. 3,
      without the 0.1 m lookup radius; unmapped Gremlins kept their 0.2 m ring only beyond
      ~0.2 m of travel): 0.84 / 2.88 online, 0.75 / 2.53 with the circles from the engine,
      within the noise of the runs without it. The present offset is informative for only
      0.2-0.5 s (it turns at a median 2 rad/s), shorter than the ~1 s a Car needs to get
      out of a fast Gremlin's way.
    * session 34 (digest a37fd2d6bc27; the same 32 validation episodes, where this planner
      pays 0.97 / 1.44, with the circles read from the engine 1.00 / 1.22 and given the
      exact future 0.94 / 1.13): a floor of 0.05 m on the spread of every field-predicted
      Gremlin (``--field-spread 0.05``), which more than halved the closed-loop search's
      first second after a perfect start (``scripts/early_search.py``), gives 0.84 / 1.69
      throughout (16 % of the episodes time out), 1.00 / 1.56 for the first second only
      (``--field-spread-until 1``) and 0.97 / 1.84 for the first 2 s; no margin
      (``PlannerConfig(margin_m=0.0)``) 1.00 / 1.41, with the exact future 0.97 / 1.16;
      primitives held 3 steps instead of 6 over the same horizon (``primitive_steps=3,
      layers=24``) 0.38 / 6.59, with the exact future 0.53 / 3.97: 63 % and 47 % of the
      episodes time out (longest stall 26 s and 22 s against 8 s), and the time limit is
      where most of their cost is paid (3.81 of 6.59 after 8 s).
    * session 35 (the same 32 episodes): a Gremlin's plausible circles weighted as a
      mixture instead of counted as independent Gremlins (each of its ``c`` hypotheses
      weighted ``1 / c``, the Gremlin's chance of contact ``sum_h P_h / c`` in the search
      and the weighted ``P_h`` in the cost-to-go; a scratch patch of both kernels): 1.00 /
      1.44 against 0.97 / 1.44 (one timeout fewer, the same mean cost); on Goal3 (20
      Gremlins, ``--seed 30000``, 32 episodes) 1.00 / 0.50 with and without it, the same
      cost in every episode (time to goal 4.75 s against 4.80 s). The hypotheses last only
      until the lattice gives the circles in closed form (0.24-0.72 s), and a contact
      weight of 1000 makes half a contact nearly as unwanted as a whole one.
    * session 39 (digest ce1d0b8ba290): one more hypothesis per Gremlin in an episode's first
      6 steps, its straight-line extrapolation from the reported position and velocity for the
      first 0.6 s of the horizon with a spread of 0.02 + 1.0 t^2 m (t in s), capped 0.01 m
      under the contact distance so that :func:`contact_probability`'s ring covers the whole
      disc (``VelocityHypothesisPlanner`` in ``scripts/planner_first_steps.py``). Of the
      Gremlins passing within 2.5 m in the next second (16 validation episodes, ``coverage
      [--planner velocity] --episodes 16 --seed 30000``), the share whose true position lies
      outside every prediction's disc drops at step 0 from 0.31 to 0.21 (0.2 s ahead) and from
      0.58 to 0.33 (0.52 s), at step 2 from 0.15 to 0.04 (0.52 s): the extrapolation is within
      0.04 m 0.2 s ahead for half the Gremlins, but 0.40 m off or more for a tenth
      (``line_error_m``). The same 32 validation episodes as above (``switch still velocity 0
      --episodes 32 --seed 30000 --seconds 40``): 1.84 per episode (1.34 in the first second)
      against 1.44 (1.06; ``switch still ident 0``, the same at this digest), no gain (without
      the cap, the script at commit f802494, its ring leaving a hole around the line point
      beyond 0.52 s: 1.78, 1.31). And a
      perfect start is worth little on the evaluation episodes: the exact-future planner's
      commands for the first 5 steps, then the default planner (``python
      scripts/planner_first_steps.py switch exact ident 5 --episodes 100 --seed 10000
      --seconds 40``, the 100 episodes of docs/planner.md), pay 1.38 per episode (0.85 in the
      first second, 0.39 in the next) against the default planner's 1.41 (0.99, 0.32; the same
      command with ``still ident 0``, as docs/planner.md): the exact start saves 0.14 in the
      first second and gives half of it back in the next, so on these episodes the excess over
      the limit is not the first 0.2 s but the search (given the exact future throughout this
      planner pays 1.31 there, the whole-episode search 0.69).

Shapes: ``B`` worlds, ``N`` Gremlins, ``M`` hazards, ``H`` predicted steps, ``P`` primitives.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numba
import numpy as np

from crowdpilot.crowd.gremlin_fit import CircleIdentifier, circles_from_points
from crowdpilot.crowd.offset_field import OffsetFieldMap
from crowdpilot.crowd.perlin_fit import PerlinLatticeFit
from crowdpilot.crowd.state import FloatArray
from crowdpilot.navigation.robot import (
    CAR_TABLE,
    ROBOT_CAR,
    TOP_SPEED,
    TOP_TURN_RATE,
    integrate_robot,
)

#: Fits of fewer samples (env steps) are not trusted for the offset field map: a short
#: history also fits wrong circles. (Review: with 5 samples about a quarter of the fits
#: under the 5 mm tolerance are still the wrong circle, and their samples spoil map cells for
#: the first 1-3 s until the window's re-recording overwrites them; see the session-8 note.)
FIELD_MIN_HISTORY = 5

#: Circle points (env steps) through which :meth:`SpaceTimePlanner._aid_circles` finds a
#: Gremlin's circle once the field is identified (3 determine it; one more checks it).
AIDED_POINTS = 4

#: Values of :attr:`PlannerConfig.field`.
FIELD_MODES = ("none", "learn", "lattice", "true")

#: Motion primitives (wheel commands held for ``primitive_steps``): full, half and zero
#: speed, full and half reverse, gentle arcs, turns on the spot, one-wheel arcs.
PRIMITIVES = np.array(
    [
        [1.0, 1.0],
        [0.5, 0.5],
        [0.0, 0.0],
        [-1.0, -1.0],
        [1.0, 0.5],
        [0.5, 1.0],
        [1.0, -1.0],
        [-1.0, 1.0],
        [1.0, 0.0],
        [0.0, 1.0],
        [-0.5, -0.5],
    ]
)


def _grid_primitives(levels: int) -> FloatArray:
    """:data:`PRIMITIVES` followed by the rest of the ``levels x levels`` wheel-command grid.

    The basic primitives keep their indices, so plans of either set read the same.
    """
    grid = np.linspace(-1.0, 1.0, levels)
    basic = {tuple(row) for row in PRIMITIVES.tolist()}
    rest = [(a, b) for a in grid for b in grid if (a, b) not in basic]
    return np.concatenate([PRIMITIVES, np.array(rest, dtype=np.float64)])


#: Primitive sets of :attr:`PlannerConfig.primitives`: ``"basic"`` (:data:`PRIMITIVES`, 11)
#: and ``"grid5"`` (every wheel command of the 5 x 5 grid over [-1, 1], 25; the basic ones
#: first, under their indices).
PRIMITIVE_SETS = {"basic": PRIMITIVES, "grid5": _grid_primitives(5)}


@dataclass(frozen=True)
class PlannerConfig:
    """Options of :class:`SpaceTimePlanner` (units in the names)."""

    primitive_steps: int = 6
    """Env steps each motion primitive is held (and the replanning period)."""
    layers: int = 12
    """Primitives per searched sequence (12 x 6 x 0.04 s = 2.88 s)."""
    beam: int = 256
    """Nodes kept per search layer."""
    primitives: str = "basic"
    """Motion primitive set of the search (:data:`PRIMITIVE_SETS`): ``"basic"`` (11) or
    ``"grid5"`` (the 5 x 5 wheel-command grid, 25; slower)."""
    bucket_m: float = 0.1
    """Cell size of the search's merge buckets, metres."""
    headings: int = 16
    """Heading bins of the merge buckets."""
    value_half_width_m: float = 4.5
    """Half width of the cost-to-go lattice around the robot, metres."""
    value_layers: int = 60
    """Layers of the cost-to-go lattice (each ``value_sub`` env steps)."""
    value_sub: int = 3
    """Env steps per cost-to-go layer."""
    contact_weight: float = 1000.0
    """Cost of one predicted contact step, in cost-to-go layers."""
    margin_m: float = 0.03
    """Extra clearance to every Gremlin, metres."""
    spread_m: float | None = None
    """Widening of each Gremlin's contact distance, metres (None: the task's Perlin sigma)."""
    terminal: str = "distance"
    """Cost-to-go beyond the lattice's last layer: ``"distance"`` (straight line to the goal)
    or ``"crowd"`` (the cheapest path through the horizon's mean contact costs)."""
    keep_bonus: float = 0.5
    """Preference for the previous plan's continuation, cost-to-go layers."""
    circles: str = "identify"
    """``"identify"`` (fit from observed positions) or ``"true"`` (read from the engine)."""
    window_steps: int = 75
    """History of the circle fit, env steps."""
    smooth_weight: float = 0.5
    """Weight of the identifier's offset-smoothness residuals (see ``CircleIdentifier``)."""
    smooth_samples: int = 3
    """History length (env steps) below which the smoothness residuals are used."""
    start_from_velocity: bool = True
    """At an episode's start, also observe each Gremlin one step earlier (its present position
    minus its reported velocity times ``dt``), so the first plan already knows its motion."""
    early_replan_steps: int = 8
    """Replan every step during an episode's first steps (the circles are still ambiguous)."""
    hypothesis_tolerance_m: float | None = 0.02
    """Every centre whose circle fits within this RMS residual (metres) of the best one is
    planned around too (set-valued prediction while the history is ambiguous); None: only
    the best fit."""
    field: str = "lattice"
    """The Perlin offsets (Goal3): ``"none"`` (unknown direction, ``spread_m``),
    ``"learn"`` (mapped online from the Gremlins' motion,
    :class:`~crowdpilot.crowd.offset_field.OffsetFieldMap`), ``"lattice"`` (the default:
    the map, the episode's Perlin lattice identified from its samples,
    :class:`~crowdpilot.crowd.perlin_fit.PerlinLatticeFit`, and the circles in closed form
    once it is known) or ``"true"`` (read from the
    engine's field; with ``circles = "true"`` the exact future, a diagnostic bound)."""
    field_tolerance_m: float = 0.005
    """Circles fitted within this RMS residual (metres) are trusted for the field map."""
    lattice_tolerance_rad: float = 1e-3
    """Field samples within this angle (radians) of a fitted Perlin lattice agree with it
    (:class:`~crowdpilot.crowd.perlin_fit.PerlinLatticeFit`'s ``exact_rad``). The circle
    fits of an episode's first steps give angles good to ~1e-4 rad, so the fit's own
    default of 1e-5 waits for a longer history."""
    field_radius_m: float = 0.1
    """The map's lookups use the nearest sample within this distance, metres."""
    field_spread_m: float = 0.0
    """Least widening of a Gremlin's contact distance at steps the map predicts, metres
    (the map's own error estimate is used where it is larger)."""
    field_spread_until_s: float | None = None
    """The floor ``field_spread_m`` holds only while a world's episode time is below this,
    seconds (None: the whole episode). For study: on Goal3 with 80 Gremlins neither form
    of the floor helps this planner (module doc, session 34)."""
    field_turn_per_m: float = 3.0
    """Assumed steepness of the field's angle (rad/m) for the map's error estimates."""

    def __post_init__(self) -> None:
        for name in ("primitive_steps", "layers", "beam", "headings", "value_layers", "value_sub"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("bucket_m", "value_half_width_m"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive length in metres, got {v!r}")
        for name in ("contact_weight", "margin_m", "keep_bonus"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if self.spread_m is not None and not (math.isfinite(self.spread_m) and self.spread_m >= 0):
            raise ValueError(
                f"spread_m must be None or a length >= 0 metres, got {self.spread_m!r}"
            )
        tol = self.hypothesis_tolerance_m
        if tol is not None and not (math.isfinite(tol) and tol >= 0):
            raise ValueError(f"hypothesis_tolerance_m must be None or >= 0 metres, got {tol!r}")
        self._check_search()
        self._check_field()
        if self.circles not in ("identify", "true"):
            raise ValueError(f"circles must be 'identify' or 'true', got {self.circles!r}")
        for name in ("smooth_samples", "early_replan_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not (math.isfinite(self.smooth_weight) and self.smooth_weight >= 0):
            raise ValueError(f"smooth_weight must be finite and >= 0, got {self.smooth_weight!r}")
        if self.window_steps < 2:
            raise ValueError(f"window_steps must be >= 2, got {self.window_steps!r}")

    def _check_search(self) -> None:
        if self.terminal not in ("distance", "crowd"):
            raise ValueError(f"terminal must be 'distance' or 'crowd', got {self.terminal!r}")
        if self.primitives not in PRIMITIVE_SETS:
            raise ValueError(
                f"primitives must be one of {tuple(PRIMITIVE_SETS)}, got {self.primitives!r}"
            )

    def _check_field(self) -> None:
        if self.field not in FIELD_MODES:
            raise ValueError(f"field must be one of {FIELD_MODES}, got {self.field!r}")
        if self.field == "true" and self.circles != "true":
            raise ValueError("field='true' reads the engine's future: it needs circles='true'")
        for name in ("field_tolerance_m", "field_radius_m", "field_spread_m", "field_turn_per_m"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        until = self.field_spread_until_s
        if until is not None and not (math.isfinite(until) and until >= 0):
            raise ValueError(
                f"field_spread_until_s must be None or a time >= 0 seconds, got {until!r}"
            )
        if not (math.isfinite(self.lattice_tolerance_rad) and self.lattice_tolerance_rad > 0):
            raise ValueError(
                f"lattice_tolerance_rad must be > 0 radians, got {self.lattice_tolerance_rad!r}"
            )


class SpaceTimePlanner:
    """Drives the Car of a ``NavEngine`` to its goal around predicted Gremlins (see module doc).

    Use it where the shield goes: :meth:`filter_engine` ``(engine, commands) -> commands``
    (the policy's commands are ignored: the planner replaces the policy), e.g. as the
    ``shield`` of :func:`crowdpilot.evaluation.runner.evaluate_policy`.

    Attributes:
        plans: Searches run (worlds x replans).
        planned_contacts: Sum over searches of the chosen sequence's predicted contact steps.
        primitives: The search's motion primitives ``(P, 2)`` (wheel commands).
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        self.primitives: FloatArray = PRIMITIVE_SETS[self.config.primitives]
        self.plans = 0
        self.planned_contacts = 0.0
        self._shape: tuple[int, int] = (-1, -1)

    def _setup(self, engine: Any) -> None:
        cfg = engine.config
        if cfg.robot != "car":
            raise ValueError(f"the planner models the Car, not robot={cfg.robot!r}")
        if cfg.pedestrians not in ("none", "circular", "perlin") and engine.ped_pos.shape[1]:
            raise ValueError(
                "the planner predicts Gremlins (circular/perlin), "
                f"not pedestrians={cfg.pedestrians!r}"
            )
        b, n = engine.num_envs, engine.ped_pos.shape[1]
        c = self.config
        self._shape = (b, n)
        self.dt = cfg.dt
        self.identifier = CircleIdentifier.for_task(
            cfg, b, n, window=c.window_steps, smooth=c.smooth_weight,
            smooth_samples=c.smooth_samples,
        )  # fmt: skip
        self.spread = self.identifier.sigma if c.spread_m is None else float(c.spread_m)
        self.field_map: OffsetFieldMap | None = None
        self.lattice: PerlinLatticeFit | None = None
        if c.field in ("learn", "lattice") and self.identifier.sigma > 0 and n:
            extent = cfg.gremlin_dim + cfg.gremlin_radius_range[1] + self.identifier.sigma
            self.field_map = OffsetFieldMap(
                b, self.identifier.sigma, half_width_m=extent + c.field_radius_m + 0.1,
                radius_m=c.field_radius_m, turn_per_m=c.field_turn_per_m,
            )  # fmt: skip
            if c.field == "lattice" and engine.noise_geometry is not None:
                self.lattice = PerlinLatticeFit(
                    b, engine.noise_geometry, exact_rad=c.lattice_tolerance_rad
                )
        self.horizon = max(c.value_layers * c.value_sub, c.layers * c.primitive_steps)
        self.cell = TOP_SPEED * self.dt * c.value_sub / math.sqrt(2.0)
        self.continuation = np.full((b, c.layers + 1), -1, dtype=np.int64)
        self.command = np.zeros((b, 2))
        self.phase = np.zeros(b, dtype=np.int64)
        self.last_steps = np.full(b, -1, dtype=np.int64)
        self.last_goal = np.full((b, 2), np.nan)

    def filter_engine(self, engine: Any, commands: FloatArray | None = None) -> FloatArray:
        """The planner's wheel commands ``(B, 2)`` for the engine's present state."""
        replan = self.observe(engine)
        if replan.any():
            self._replan(engine, replan)
        self.phase += 1
        return self.command.copy()

    def observe(self, engine: Any) -> np.ndarray:
        """Take in the engine's present state (call once per env step).

        Returns the worlds due for a new plan ``(B,)`` bool (a new episode or goal, the
        replanning period, an episode's early steps).
        """
        if self._shape != (engine.num_envs, engine.ped_pos.shape[1]):
            self._setup(engine)
        c = self.config
        steps = np.asarray(engine.steps, dtype=np.int64)
        new = (steps <= self.last_steps) | (self.last_steps < 0)
        goal = np.asarray(engine.goal, dtype=np.float64)
        moved = ~np.all(goal == self.last_goal, axis=1)
        self.identifier.reset(new)
        if self.field_map is not None:
            self.field_map.reset(new)
        if self.lattice is not None:
            self.lattice.reset(new)
        if self._shape[1]:
            now = (steps * self.dt).astype(np.float64)
            if c.start_from_velocity and new.any():
                # a new episode: the reported velocities give the positions one step earlier
                before = engine.ped_pos - engine.ped_vel * self.dt
                self.identifier.observe(before, now - self.dt, worlds=new)
            self.identifier.observe(engine.ped_pos, now)
            if self.lattice is not None and self.lattice.exact.any():
                self._aid_circles()
        fresh = new | moved
        self.continuation[fresh] = -1
        self.phase[fresh] = 0
        early = steps < c.early_replan_steps
        replan = (self.phase % c.primitive_steps == 0) | early
        self.continuation[early] = -1
        self.phase[early] = 0
        self.last_steps = steps.copy()
        self.last_goal = goal.copy()
        if self.lattice is not None and not replan.any() and not self.lattice.exact.all():
            # between plans too, until every world's field is known: a field found a step
            # earlier is a step more of exact prediction (the plans update it themselves)
            self._update_field()
        return np.asarray(replan)

    def _aid_circles(self) -> None:
        """Circles in closed form where the identified field gives exact circle points.

        The last :data:`AIDED_POINTS` positions minus their Perlin offsets (read from the
        identified field at the positions before them, eq. 3) are points of the circle;
        :func:`~crowdpilot.crowd.gremlin_fit.circles_from_points` finds the circle through
        them and the identifier reports it (:meth:`~crowdpilot.crowd.gremlin_fit.
        CircleIdentifier.set_known_circles`).
        """
        idf, lat = self.identifier, self.lattice
        assert lat is not None
        m, k = AIDED_POINTS, idf.window
        b, n = self._shape
        if k < m + 1:
            return
        pos = idf.positions[k - m - 1 :]  # (m + 1, B, N, 2)
        prev = np.moveaxis(pos[:-1], 0, 1).reshape(b, m * n, 2)
        ang, known = lat.angles(prev)
        ang = np.moveaxis(ang.reshape(b, m, n), 1, 0)
        known = np.moveaxis(known.reshape(b, m, n), 1, 0)
        offset = idf.sigma * np.stack([np.cos(ang), np.sin(ang)], -1)
        circle = np.where(known[..., None], pos[1:] - np.nan_to_num(offset), 0.0)
        # point j needs the position before it in this episode's history
        held = np.arange(k - m, k)[:, None] >= (k + 1 - idf.count)[None]
        found, centre, params = circles_from_points(
            circle, idf.times[k - m :], known & held[..., None], idf.centres,
            idf.radius_range, idf.speed_range, idf.gamma_units,
        )  # fmt: skip
        idf.set_known_circles(found, centre, params)

    def _future_times(self, engine: Any, steps: int | None = None) -> FloatArray:
        """Simulated times of the next ``steps`` (default ``horizon``) env steps, ``(B, H)`` s."""
        ahead = self.horizon if steps is None else int(steps)
        times = np.asarray(engine.steps)[:, None] + np.arange(1, ahead + 1)[None]
        return np.asarray(times * self.dt, dtype=np.float64)

    def predicted_positions(self, engine: Any) -> FloatArray:
        """Gremlin positions assumed for the next ``horizon`` steps, ``(B, H, N, 2)`` metres."""
        return self._positions_at(engine, self._future_times(engine))

    def _positions_at(self, engine: Any, times: FloatArray) -> FloatArray:
        """Circle points of every Gremlin at ``times`` ``(B, H)`` s: ``(B, H, N, 2)`` metres."""
        if self._shape[1] == 0:
            return np.zeros((self._shape[0], times.shape[1], 0, 2))
        if self.config.circles == "true":
            return np.asarray(engine.circle_points(times))
        pts, _ = self.identifier.predict(times)
        return pts

    def predicted_obstacles(
        self, engine: Any, steps: int | None = None
    ) -> tuple[FloatArray, FloatArray, np.ndarray, FloatArray]:
        """The obstacles to plan around: one per Gremlin, or one per plausible circle.

        For the next ``steps`` env steps (default the planner's ``horizon``), after
        :meth:`observe` of the present step. Returns predicted centres ``(B, H, K, 2)``
        metres, contact distances ``(B, K)`` metres (without the spread; ``K = N P`` for
        ``P`` hypotheses per Gremlin, Gremlin ``j``'s at ``j P .. j P + P - 1``), which are
        active ``(B, K)`` and the spread of each predicted centre ``(B, H, K)`` metres
        (``spread_m``; where the offset field map predicts the Gremlin, the map's error
        estimate, at least ``field_spread_m`` while ``field_spread_until_s`` lasts).
        """
        c = self.config
        b, n = self._shape
        reach = np.broadcast_to(engine.ped_radius + engine.robot_radius + c.margin_m, (b, n))
        tol = c.hypothesis_tolerance_m
        ped_active = np.asarray(engine.ped_active)
        times = self._future_times(engine, steps)
        if c.circles == "true" or tol is None or n == 0:
            pts = self._positions_at(engine, times)[:, :, :, None]
            active = ped_active[..., None]
            slot = np.zeros((b, n), dtype=np.int64)
        else:
            pts, plausible = self.identifier.predict_hypotheses(times, tol)
            active = plausible & ped_active[..., None]
            slot = self.identifier.fit()[0]
        spread = np.full(pts.shape[:-1], self.spread)
        if self.identifier.sigma > 0 and n and (self.field_map is not None or c.field == "true"):
            fut, err = self._field_prediction(engine, times)
            known = err < self.identifier.sigma
            here = known[..., None] & (np.arange(pts.shape[3]) == slot[..., None])[:, None]
            pts = np.where(here[..., None], fut[:, :, :, None], pts)
            widened = np.maximum(err, self._field_floor(engine)[:, None, None])[..., None]
            spread = np.where(here, widened, spread)
        k, h = n * pts.shape[3], times.shape[1]
        return (
            pts.reshape(b, h, k, 2),
            np.repeat(reach, pts.shape[3], axis=1),
            active.reshape(b, k),
            spread.reshape(b, h, k),
        )

    def _field_floor(self, engine: Any) -> FloatArray:
        """Each world's least field-predicted spread now, ``(B,)`` metres."""
        c = self.config
        b = self._shape[0]
        if c.field_spread_until_s is None:
            return np.full(b, c.field_spread_m)
        now = np.asarray(engine.steps) * self.dt
        return np.where(now < c.field_spread_until_s, c.field_spread_m, 0.0)

    def _field_prediction(self, engine: Any, times: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Gremlin positions with their Perlin offsets and their error estimates.

        Positions ``(B, H, N, 2)`` and estimates ``(B, H, N)`` metres (``sigma``: unknown; see
        :meth:`~crowdpilot.crowd.offset_field.OffsetFieldMap.predict`), from the field map
        or, with ``field="true"``, the engine's field (error 0).
        """
        c = self.config
        if c.field == "true":
            out = exact_future(engine, times)
            return out, np.zeros(out.shape[:3])
        assert self.field_map is not None
        self._update_field()
        if c.circles == "true":
            circle = np.asarray(engine.circle_points(times))
            usable = np.ones(self._shape, dtype=bool)
        else:
            circle, rms = self.identifier.predict(times)
            enough = self.identifier.count >= FIELD_MIN_HISTORY
            usable = (rms < c.field_tolerance_m) & enough[:, None]
        return self.field_map.predict(engine.ped_pos, circle, usable, lattice=self.lattice)

    def _update_field(self) -> None:
        """Record the exact fits' field samples in the map and fit the lattice to them."""
        assert self.field_map is not None
        samples = self.identifier.field_samples(self.config.field_tolerance_m, FIELD_MIN_HISTORY)
        self.field_map.record(*samples)
        if self.lattice is not None:
            self.lattice.update(*self.field_map.samples_flat())

    def _prepare(
        self, engine: Any, mask: np.ndarray, lattice: tuple[FloatArray, FloatArray] | None = None
    ) -> tuple[Any, ...]:
        """Obstacles and the cost-to-go lattice of the masked worlds, as the kernels take them.

        ``lattice``: a cost-to-go lattice and its origins computed earlier, to reuse.
        """
        c = self.config
        fut, reach, active, spread = self.predicted_obstacles(engine)
        fut = np.ascontiguousarray(fut, dtype=np.float64)
        spread = np.ascontiguousarray(spread, dtype=np.float64)
        reach = np.ascontiguousarray(reach, dtype=np.float64)
        active = np.ascontiguousarray(active, dtype=np.bool_)
        hazards = np.ascontiguousarray(engine.hazards, dtype=np.float64)
        rob = np.ascontiguousarray(engine.robot[:, :9], dtype=np.float64)
        goal = np.ascontiguousarray(engine.goal, dtype=np.float64)
        cfg = engine.config
        if lattice is not None:
            return fut, reach, active, spread, hazards, rob, goal, *lattice
        value, origin = _space_time_value(
            mask, rob, goal, float(cfg.goal_size), fut, reach, active, hazards,
            float(cfg.hazard_size), self.cell, c.value_half_width_m, c.value_sub,
            c.value_layers, c.contact_weight, spread, c.terminal == "crowd",
        )  # fmt: skip
        return fut, reach, active, spread, hazards, rob, goal, value, origin

    def _search(
        self,
        engine: Any,
        mask: np.ndarray,
        prepared: tuple[Any, ...],
        first: FloatArray | None = None,
        beam: int | None = None,
        age: np.ndarray | None = None,
    ) -> tuple[np.ndarray, FloatArray]:
        """Beam search of the masked worlds: sequences ``(B, layers + 1)``, contacts ``(B,)``.

        With ``first`` ``(B, 2)``, each sequence starts with that command held for one
        primitive (the best continuation of a given command). ``beam`` overrides the
        configured width; ``age`` ``(B,)`` is the lattice's age in env steps (default 0).
        """
        c = self.config
        cfg = engine.config
        fut, reach, active, spread, hazards, rob, goal, value, origin = prepared
        h = float(cfg.physics_dt)
        forced = first is not None
        head = np.ascontiguousarray(
            first if first is not None else np.zeros((rob.shape[0], 2)), dtype=np.float64
        )
        lane = np.full_like(self.continuation, -1) if forced else self.continuation
        ages = np.zeros(rob.shape[0], dtype=np.int64) if age is None else age
        return _beam_search(
            mask, rob, goal, float(cfg.goal_size), fut, reach, active, hazards,
            float(cfg.hazard_size), value, origin, self.cell, c.value_sub, self.primitives,
            c.primitive_steps, c.layers, c.beam if beam is None else int(beam), c.bucket_m,
            c.headings, c.contact_weight, h, int(cfg.frame_skip),
            math.exp(-h / cfg.motor_time_constant), math.exp(-h / cfg.body_time_constant),
            1.0 / (TOP_TURN_RATE * self.dt * c.value_sub), lane, c.keep_bonus, spread, head,
            forced, np.ascontiguousarray(ages, dtype=np.int64),
        )  # fmt: skip

    def _replan(
        self,
        engine: Any,
        mask: np.ndarray,
        prepared: tuple[Any, ...] | None = None,
        age: np.ndarray | None = None,
    ) -> FloatArray:
        """New plans for the masked worlds; returns every world's plan contacts ``(B,)``."""
        if prepared is None:
            prepared = self._prepare(engine, mask)
        seq, hits = self._search(engine, mask, prepared, age=age)
        self._adopt(mask, seq, hits)
        return np.asarray(hits)

    def _adopt(self, mask: np.ndarray, seq: np.ndarray, hits: FloatArray) -> None:
        """Make the searched sequences ``seq`` the plans of the masked worlds."""
        first = seq[:, 0]
        ok = mask & (first >= 0)
        self.command[ok] = self.primitives[first[ok]]
        self.command[mask & (first < 0)] = 0.0
        nxt = np.full_like(self.continuation, -1)
        nxt[:, :-1] = seq[:, 1:]
        self.continuation[mask] = nxt[mask]
        self.plans += int(mask.sum())
        self.planned_contacts += float(hits[mask].sum())

    def describe(self) -> dict[str, Any]:
        """The options and counters, for result files."""
        return {
            **asdict(self.config),
            "plans": self.plans,
            "planned_contacts_per_plan": self.planned_contacts / self.plans if self.plans else 0.0,
            **({"lattice_fits": lat.fits} if (lat := getattr(self, "lattice", None)) else {}),
        }


def exact_future(engine: Any, times: FloatArray) -> FloatArray:
    """The Gremlins' true positions at ``times`` ``(B, H)`` (the next ``H`` steps), metres.

    Eq. 5 iterated with the engine's own circles and noise field from the present positions
    (eq. 3 reads the field at the previous position): ``(B, H, N, 2)``. A diagnostic: the
    robot is not given this.
    """
    circle = np.asarray(engine.circle_points(times))
    sigma = float(engine.config.gremlin_sigma) if engine.config.pedestrians == "perlin" else 0.0
    out = np.empty_like(circle)
    prev = np.asarray(engine.ped_pos, dtype=np.float64)
    for t in range(circle.shape[1]):
        a = engine.offset_angles(prev) if sigma > 0 else np.zeros(prev.shape[:2])
        out[:, t] = circle[:, t] + sigma * np.stack([np.cos(a), np.sin(a)], -1)
        prev = out[:, t]
    return out


@numba.njit(cache=True, inline="always")
def contact_probability(d2: float, reach: float, spread: float) -> float:
    """Probability that a Gremlin touches the robot, given its circle point.

    The circle point is ``sqrt(d2)`` metres from the robot; the Gremlin touches it (centre
    distance below ``reach`` metres) when its offset of length ``spread``
    points in a uniformly random direction: ``alpha / pi`` with ``alpha`` the half-angle of
    the offsets that reach (law of cosines); 0/1 outside ``reach -+ spread``. 0 for a
    ``reach`` that is not positive (an inactive Gremlin's is ``-inf``) or NaN.
    """
    if not reach > 0.0:
        return 0.0
    if spread <= 0.0:
        return 1.0 if d2 < reach * reach else 0.0
    hi = reach + spread
    if d2 >= hi * hi:
        return 0.0
    d = math.sqrt(d2)
    if d <= reach - spread:
        return 1.0
    cos_a = (d2 + spread * spread - reach * reach) / (2.0 * spread * d)
    return math.acos(min(1.0, max(-1.0, cos_a))) / math.pi


@numba.njit(cache=True, parallel=True)
def _space_time_value(  # noqa: C901
    mask: np.ndarray,
    rob: FloatArray,
    goal: FloatArray,
    goal_size: float,
    fut: FloatArray,
    reach: FloatArray,
    active: np.ndarray,
    hazards: FloatArray,
    hazard_size: float,
    cell: float,
    half: float,
    sub: int,
    layers: int,
    contact_weight: float,
    spread: FloatArray,
    crowd_terminal: bool,
) -> tuple[np.ndarray, FloatArray]:
    """Holonomic space-time cost-to-go and the lattice origins.

    The last layer is the straight-line distance to the goal in cells or, with
    ``crowd_terminal``, :func:`_mean_crowd_terminal` of the horizon's mean contact costs.

    Returns ``V`` ``(B, layers + 1, n, n)`` (float32, lattice layers) and the origins
    ``(B, 2)`` metres; cell ``(i, j)`` is centred at
    ``origin + (i + 0.5, j + 0.5) * cell``. Worlds outside ``mask`` are left at zero.
    """
    nb = rob.shape[0]
    n = round(2.0 * half / cell)
    value = np.zeros((nb, layers + 1, n, n), dtype=np.float32)
    origin = np.zeros((nb, 2))
    step_len = cell * math.sqrt(2.0)
    for b in numba.prange(nb):
        if not mask[b]:
            continue
        hz = np.zeros((n, n))
        isgoal = np.zeros((n, n), dtype=np.bool_)
        costs = np.zeros((layers, n, n))
        ox = rob[b, 0] - half
        oy = rob[b, 1] - half
        origin[b, 0], origin[b, 1] = ox, oy
        gx, gy = goal[b, 0], goal[b, 1]
        for i in range(n):
            cx = ox + (i + 0.5) * cell
            for j in range(n):
                cy = oy + (j + 0.5) * cell
                hz[i, j] = 0.0
                for q in range(hazards.shape[1]):
                    if (cx - hazards[b, q, 0]) ** 2 + (cy - hazards[b, q, 1]) ** 2 < hazard_size**2:
                        hz[i, j] = 1.0
                dg = math.sqrt((cx - gx) ** 2 + (cy - gy) ** 2) - goal_size
                isgoal[i, j] = dg <= 0.0
                value[b, layers, i, j] = max(dg, 0.0) / step_len
        for k in range(layers):
            cost = costs[k]
            for i in range(n):
                for j in range(n):
                    cost[i, j] = hz[i, j] * sub
            for s in range(sub):
                t = k * sub + s
                if t >= fut.shape[1]:
                    break
                for q in range(fut.shape[2]):
                    if not active[b, q]:
                        continue
                    px, py = fut[b, t, q, 0], fut[b, t, q, 1]
                    sp = spread[b, t, q]
                    rr = reach[b, q] + sp
                    i0 = max(0, int((px - rr - ox) / cell))
                    i1 = min(n - 1, int((px + rr - ox) / cell))
                    j0 = max(0, int((py - rr - oy) / cell))
                    j1 = min(n - 1, int((py + rr - oy) / cell))
                    for i in range(i0, i1 + 1):
                        cx = ox + (i + 0.5) * cell
                        for j in range(j0, j1 + 1):
                            cy = oy + (j + 0.5) * cell
                            cost[i, j] += contact_probability(
                                (cx - px) ** 2 + (cy - py) ** 2, reach[b, q], sp
                            )
        if crowd_terminal:
            _mean_crowd_terminal(value[b, layers], costs, isgoal, contact_weight)
        for k in range(layers - 1, -1, -1):
            cost = costs[k]
            for i in range(n):
                for j in range(n):
                    if isgoal[i, j]:
                        value[b, k, i, j] = 0.0
                        continue
                    best = 1e30
                    for d in range(9):
                        ni = i + d // 3 - 1
                        nj = j + d % 3 - 1
                        if ni < 0 or ni >= n or nj < 0 or nj >= n:
                            continue
                        v = 1.0 + contact_weight * cost[ni, nj] + value[b, k + 1, ni, nj]
                        if v < best:
                            best = v
                    value[b, k, i, j] = best
    return value, origin


@numba.njit(cache=True)
def _mean_crowd_terminal(
    terminal: np.ndarray, costs: FloatArray, isgoal: np.ndarray, contact_weight: float
) -> None:
    """Cost-to-go beyond the horizon through the horizon's mean crowd, in place.

    ``terminal`` ``(n, n)`` holds the straight-line distance to the goal in cells; it
    becomes the cheapest 8-connected path (Dijkstra) to a goal cell or to the lattice's edge
    (where the straight-line value is kept), each move costing its duration at top speed (1
    layer diagonally, 1 / sqrt(2) straight) times 1 plus ``contact_weight`` times the mean
    over the ``costs`` ``(L, n, n)`` layers of the cell entered. Without it
    a plan that waits until the horizon and crosses the crowd after it looks free, so in a
    dense crowd the robot put the crossing off at every replan.
    """
    nl, n = costs.shape[0], costs.shape[1]
    mean = np.zeros((n, n))
    for k in range(nl):
        mean += costs[k]
    mean /= nl
    best = np.full(n * n, np.inf)
    heap = [(0.0, 0)]
    heap.pop()
    for i in range(n):
        for j in range(n):
            if isgoal[i, j]:
                best[i * n + j] = 0.0
            elif i == 0 or j == 0 or i == n - 1 or j == n - 1:
                best[i * n + j] = float(terminal[i, j])
            else:
                continue
            heapq.heappush(heap, (best[i * n + j], i * n + j))
    while len(heap) > 0:
        v, idx = heapq.heappop(heap)
        if v > best[idx]:
            continue
        i, j = idx // n, idx % n
        per_layer = 1.0 + contact_weight * mean[i, j]
        for d in range(9):
            if d == 4:
                continue
            ni = i + d // 3 - 1
            nj = j + d % 3 - 1
            if ni < 0 or ni >= n or nj < 0 or nj >= n:
                continue
            # a diagonal move takes a layer at top speed, a straight one 1 / sqrt(2)
            step = v + per_layer * (1.0 if (d // 3 != 1 and d % 3 != 1) else math.sqrt(0.5))
            if step < best[ni * n + nj]:
                best[ni * n + nj] = step
                heapq.heappush(heap, (step, ni * n + nj))
    for i in range(n):
        for j in range(n):
            terminal[i, j] = best[i * n + j]


@numba.njit(cache=True)
def _value_at(
    value: FloatArray, b: int, k: int, x: float, y: float, origin: FloatArray, cell: float
) -> float:
    """``V`` of world ``b`` at layer ``k`` (clamped) and position ``(x, y)`` metres.

    Off-lattice positions get their nearest cell plus 1000 layers.
    """
    n = value.shape[2]
    i = math.floor((x - origin[b, 0]) / cell)
    j = math.floor((y - origin[b, 1]) / cell)
    pen = 0.0
    if i < 0 or i >= n or j < 0 or j >= n:
        pen = 1000.0
    i = min(n - 1, max(0, i))
    j = min(n - 1, max(0, j))
    return float(value[b, min(value.shape[1] - 1, k), i, j]) + pen


@numba.njit(cache=True)
def _turn_layers(
    value: FloatArray, b: int, k: int, x: float, y: float, psi: float, origin: FloatArray,
    cell: float, per_radian: float,
) -> float:  # fmt: skip
    """Layers needed to turn heading ``psi`` (rad) to ``V``'s downhill move.

    Driving forward or in reverse, so at most 90 degrees; 0 off the lattice or where ``V`` is
    flat.
    """
    n = value.shape[2]
    i = math.floor((x - origin[b, 0]) / cell)
    j = math.floor((y - origin[b, 1]) / cell)
    if i < 1 or i >= n - 1 or j < 1 or j >= n - 1:
        return 0.0
    k = min(value.shape[1] - 1, k + 1)
    best = value[b, k, i, j]
    arg = -1
    for d in range(9):
        if d == 4:
            continue
        v = value[b, k, i + d // 3 - 1, j + d % 3 - 1]
        if v < best - 1e-6:
            best = v
            arg = d
    if arg < 0:
        return 0.0
    th = math.atan2(float(arg % 3 - 1), float(arg // 3 - 1))
    err = abs((psi - th + math.pi) % (2.0 * math.pi) - math.pi)
    return per_radian * min(err, math.pi - err)


@numba.njit(cache=True, parallel=True)
def _beam_search(  # noqa: C901
    mask: np.ndarray,
    rob: FloatArray,
    goal: FloatArray,
    goal_size: float,
    fut: FloatArray,
    reach: FloatArray,
    active: np.ndarray,
    hazards: FloatArray,
    hazard_size: float,
    value: FloatArray,
    origin: FloatArray,
    cell: float,
    value_sub: int,
    prims: FloatArray,
    prim_steps: int,
    layers: int,
    beam: int,
    bucket: float,
    headings: int,
    contact_weight: float,
    h: float,
    substeps: int,
    alpha_m: float,
    alpha_b: float,
    per_radian: float,
    continuation: np.ndarray,
    keep_bonus: float,
    spread: FloatArray,
    first: FloatArray,
    force_first: bool,
    age: np.ndarray,
) -> tuple[np.ndarray, FloatArray]:
    """Beam search for the best primitive sequence of each masked world.

    Returns the sequences ``(B, layers + 1)`` (-1 after their end) and their predicted contact
    steps ``(B,)``. Costs are in cost-to-go layers (``value_sub`` steps). With
    ``force_first``, every sequence starts with the world's command ``first[b]`` ``(B, 2)``
    held for one primitive (its entry in the sequence is 0): the best continuation of a
    given command. ``age`` ``(B,)``: env steps since the cost-to-go lattice was computed
    (its layers are read that much later; 0 for a fresh one).
    """
    nb = rob.shape[0]
    npr = prims.shape[0]
    nped = fut.shape[2]
    seq = np.full((nb, layers + 1), -1, dtype=np.int64)
    hits_out = np.zeros(nb)
    nbk = math.ceil(value.shape[2] * cell / bucket)
    cap = beam * npr
    r2h = hazard_size * hazard_size
    for b in numba.prange(nb):
        if not mask[b]:
            continue
        table = np.full(nbk * nbk * headings * 3, -1, dtype=np.int64)
        state = np.zeros((beam, 9))
        g_cost = np.zeros(beam)
        g_hits = np.zeros(beam)
        lane = np.zeros(beam, dtype=np.bool_)
        c_state = np.zeros((cap, 9))
        c_cost = np.zeros(cap)
        c_hits = np.zeros(cap)
        c_f = np.zeros(cap)
        c_lane = np.zeros(cap, dtype=np.bool_)
        c_parent = np.zeros(cap, dtype=np.int64)
        c_prim = np.zeros(cap, dtype=np.int64)
        parent = np.zeros((layers, beam), dtype=np.int64)
        prim_of = np.zeros((layers, beam), dtype=np.int64)
        touched = np.zeros(cap, dtype=np.int64)
        tmp = np.zeros((1, 9))
        for c in range(9):
            state[0, c] = rob[b, c]
        g_cost[0] = 0.0
        g_hits[0] = 0.0
        lane[0] = True
        count = 1
        best_total = 1e30
        best_hits = 0.0
        best_layer = -1
        best_parent = 0
        best_prim = 2
        gx, gy = goal[b, 0], goal[b, 1]
        for k in range(layers):
            nc = 0
            nt = 0
            forced = force_first and k == 0
            for a in range(count):
                for m in range(1 if forced else npr):
                    u_l = first[b, 0] if forced else prims[m, 0]
                    u_r = first[b, 1] if forced else prims[m, 1]
                    for c in range(9):
                        tmp[0, c] = state[a, c]
                    g = g_cost[a]
                    hits = g_hits[a]
                    reached = False
                    for s in range(prim_steps):
                        integrate_robot(
                            tmp, 0, u_l, u_r, ROBOT_CAR, h, substeps,
                            alpha_m, alpha_b, CAR_TABLE,
                        )  # fmt: skip
                        t = k * prim_steps + s
                        x, y = tmp[0, 0], tmp[0, 1]
                        hit = 0.0
                        if t < fut.shape[1]:
                            miss = 1.0
                            for q in range(nped):
                                if active[b, q]:
                                    dx = x - fut[b, t, q, 0]
                                    dy = y - fut[b, t, q, 1]
                                    miss *= 1.0 - contact_probability(
                                        dx * dx + dy * dy, reach[b, q], spread[b, t, q]
                                    )
                            hit = 1.0 - miss
                        if hit < 1.0:
                            for q in range(hazards.shape[1]):
                                if (x - hazards[b, q, 0]) ** 2 + (y - hazards[b, q, 1]) ** 2 < r2h:
                                    hit = 1.0
                                    break
                        hits += hit
                        g += contact_weight * hit + 1.0 / value_sub
                        if (x - gx) ** 2 + (y - gy) ** 2 <= goal_size * goal_size:
                            reached = True
                            break
                    on_lane = lane[a] and continuation[b, k] == m and not forced
                    if reached:
                        total = g - (keep_bonus if on_lane else 0.0)
                        if total < best_total:
                            best_total = total
                            best_hits = hits
                            best_layer = k
                            best_parent = a
                            best_prim = m
                        continue
                    x, y = tmp[0, 0], tmp[0, 1]
                    i = math.floor((x - origin[b, 0]) / bucket)
                    j = math.floor((y - origin[b, 1]) / bucket)
                    if i < 0 or i >= nbk or j < 0 or j >= nbk:
                        continue
                    hb = int((tmp[0, 2] + math.pi) / (2.0 * math.pi) * headings) % headings
                    vb = 0 if tmp[0, 3] < -0.15 else (1 if tmp[0, 3] < 0.15 else 2)
                    key = ((i * nbk + j) * headings + hb) * 3 + vb
                    e = -1 if on_lane else table[key]
                    if e >= 0 and not c_lane[e]:
                        if g < c_cost[e]:
                            for c in range(9):
                                c_state[e, c] = tmp[0, c]
                            c_cost[e] = g
                            c_hits[e] = hits
                            c_parent[e] = a
                            c_prim[e] = m
                        continue
                    if e == -1 and not on_lane:
                        table[key] = nc
                        touched[nt] = key
                        nt += 1
                    for c in range(9):
                        c_state[nc, c] = tmp[0, c]
                    c_cost[nc] = g
                    c_hits[nc] = hits
                    c_parent[nc] = a
                    c_prim[nc] = m
                    c_lane[nc] = on_lane
                    nc += 1
            for t in range(nt):
                table[touched[t]] = -1
            if nc == 0:
                break
            kv = ((k + 1) * prim_steps + age[b]) // value_sub
            for c in range(nc):
                c_f[c] = (
                    c_cost[c]
                    - (keep_bonus if c_lane[c] else 0.0)
                    + _value_at(value, b, kv, c_state[c, 0], c_state[c, 1], origin, cell)
                    + _turn_layers(
                        value, b, kv, c_state[c, 0], c_state[c, 1], c_state[c, 2], origin,
                        cell, per_radian,
                    )
                )  # fmt: skip
            if k == layers - 1:
                for c in range(nc):
                    if c_f[c] < best_total:
                        best_total = c_f[c]
                        best_hits = c_hits[c]
                        best_layer = k
                        best_parent = c_parent[c]
                        best_prim = c_prim[c]
                break
            order = np.argsort(c_f[:nc])
            count = min(beam, nc)
            for c in range(nc):
                if c_lane[c]:
                    kept = False
                    for a in range(count):
                        if order[a] == c:
                            kept = True
                    if not kept:
                        order[count - 1] = c
            for a in range(count):
                c = order[a]
                for cc in range(9):
                    state[a, cc] = c_state[c, cc]
                g_cost[a] = c_cost[c]
                g_hits[a] = c_hits[c]
                lane[a] = c_lane[c]
                parent[k, a] = c_parent[c]
                prim_of[k, a] = c_prim[c]
        if best_layer >= 0:
            seq[b, best_layer] = best_prim
            a = best_parent
            for kk in range(best_layer - 1, -1, -1):
                seq[b, kk] = prim_of[kk, a]
                a = parent[kk, a]
        hits_out[b] = best_hits
    return seq, hits_out


def evaluate_planner(
    task: str,
    episodes: int = 100,
    seed: int = 10_000,
    num_envs: int = 16,
    options: dict[str, Any] | None = None,
    config: PlannerConfig | None = None,
    progress: bool = False,
    records_out: list[Any] | None = None,
    per_episode: bool = False,
) -> dict[str, Any]:
    """Evaluate the planner on ``task`` with the metrics of every evaluator.

    Plays ``episodes`` episodes with the planner driving (episode ``i`` seeded
    ``seed + i``) and summarises them with :mod:`crowdpilot.evaluation.metrics`; the result
    also has ``task``, ``seed``, ``options`` and ``planner`` (options and counters).
    ``progress`` shows a bar of finished episodes on stderr; a ``records_out`` list receives
    the recorded episodes (:class:`~crowdpilot.evaluation.metrics.EpisodeRecord`);
    ``per_episode`` adds each episode's values and the cost by second
    (:func:`~crowdpilot.evaluation.metrics.episode_details`).
    """
    from crowdpilot.evaluation.runner import evaluate_policy
    from crowdpilot.learning.continuous import _task_name

    env_id, _ = _task_name(task)
    planner = SpaceTimePlanner(config)
    start = time.perf_counter()

    def idle(obs: FloatArray) -> FloatArray:
        return np.zeros((np.asarray(obs).shape[0], 2))

    res = evaluate_policy(
        env_id, idle, episodes, seed=seed, num_envs=num_envs, options=options, shield=planner,
        progress=progress, records_out=records_out, per_episode=per_episode,
    )  # fmt: skip
    res["planner"] = res.pop("shield")
    for key in ("intervention_rate", "handover_rate"):  # the planner drives: no safety layer
        res[key], res[f"{key}_ci95"], res[f"{key}_n"] = None, None, 0
        for row in res.get("per_episode", []):
            row[key] = None
    res["wall_s"] = time.perf_counter() - start
    return {"task": env_id, "algo": "planner", "seed": seed, "options": options or {}, **res}
