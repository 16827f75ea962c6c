openapi: 3.1.0
info:
  title: drape
  summary: Clothed point clouds for posed human bodies (FreeCloth-style hybrid model on ONNX Runtime)
  description: 'drape dresses a posed human body in a garment and returns the clothed body as a point cloud:

    points (N, 3) float32 metres, unit normals (N, 3) and a label per point (0 unclothed body,

    1 deformed body, 2 generated garment).


    **Input.** `vertices`: the posed body in the bundle template''s vertex order (`GET /v1/template`),

    (V, 3) float32 metres, anywhere in the world and facing any way; the output follows the input''s

    translation and yaw exactly. Optional: `canonical_vertices` (the same body in its rest pose),

    `vtransf` (per-vertex local-to-world rotations, else estimated), or `pose` instead of vertices

    (Anny rig rotations + root translation, for bundles on the Anny template). A motion bundle

    (`GET /v1/model`: `engine.motion`) also reads how the body moves: send `previous_vertices` (the

    body a frame before, or `engine.motion_lag_s` before where the bundle has that lag) and `dt`

    (seconds, default that lag, else 1/30), or over the WebSocket and TCP streams nothing at all (the

    stream keeps the last answered frames; `fps` says what the frame ids count); without them a frame

    is a still pose.


    **Bodies.** `application/json`; `application/octet-stream` = raw little-endian float32 V x 3

    (B x V x 3 for a batch) with the options as query parameters; `application/x-npy` = one `.npy`

    array. **Responses** by `Accept` (or `?format=`): `application/json`,

    `application/octet-stream` (points f32 N x 3 | normals f32 N x 3 | labels u8 N; counts in

    `X-Drape-Points`), `application/x-npy` (f32 N x 7: x y z nx ny nz label), `model/ply`

    (binary little-endian, normals, colours and labels; trimesh, Open3D, Unity Pcx),

    `model/gltf-binary` (a POINTS primitive).


    **Errors.** Every refused request gets `{"error": ..., "detail": ...}` with a 4xx status

    (413 for too large bodies, 503 + `Retry-After` when the service is busy or not ready).

    **Auth.** With `DRAPE_API_KEY` set, every route except the probes, `/metrics` and this document

    needs `Authorization: Bearer <key>`.

    '
  version: 1.0.0
paths:
  /healthz:
    get:
      tags:
      - ops
      summary: 'Liveness: the process answers'
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
              example:
                status: alive
                uptime_s: 12.3
  /readyz:
    get:
      tags:
      - ops
      summary: 'Readiness: bundle verified and warm-up inference done; 503 while draining'
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
              example:
                status: ready
                bundle: default
                warmup_s: 2.1
        '503':
          description: busy (DRAPE_MAX_IN_FLIGHT reached) or not ready; see Retry-After
          headers:
            Retry-After:
              description: seconds
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: not ready
                detail: warming up (first inference per garment)
  /metrics:
    get:
      tags:
      - ops
      summary: Prometheus metrics
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Prometheus text exposition format
          content:
            application/json:
              schema: {}
            text/plain:
              schema:
                type: string
              example: 'drape_http_requests_total{method="POST",route="/v1/clothe",status="200"} 12.0

                '
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v1/garments:
    get:
      tags:
      - info
      summary: The bundle's garments
      operationId: garments_v1_garments_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Garments'
              example:
                default: knee_skirt
                garments:
                - name: knee_skirt
                  index: 0
                  description: knee-length A-line skirt
                  length: 0.55
                  flare: 0.35
                  tightness: 0.2
                  num_generated: 4096
                  merged_points: 41000
                  cut_map:
                    unclothed: 13240
                    deformed: 27900
                    generated: 6771
                code:
                  global_dim: 64
                  local_dim: 32
                mix_rule: 'weights are normalised to sum 1 and the codes interpolated; a body point is generated
                  (region 2) if it is region 2 for any garment with weight > 0, deformed if region 1 for any of
                  them, else unclothed (the element-wise maximum of the cut maps); generator points: the largest
                  num_generated among them'
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v1/template:
    get:
      tags:
      - info
      summary: The body template (JSON), or its canonical mesh as PLY
      operationId: template_v1_template_get
      parameters:
      - name: format
        in: query
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Format
      responses:
        '200':
          description: 'the template (JSON) or its canonical mesh (PLY, Accept: model/ply or ?format=ply)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Template'
              example:
                id: anny-default
                num_verts: 13718
                num_faces: 27420
                num_points: 47911
                units: m
                up_axis: +z
                front_axis: -y
                left_axis: +x
                vertex_order: the rows of the bundle's template.npz 'verts' (the canonical mesh served as PLY)
                has_skinning: true
                pose_input: true
                bones:
                - root
                - pelvis.L
                - '...'
            model/ply:
              schema:
                type: string
                format: binary
              description: binary little-endian PLY triangle mesh
        '406':
          description: no acceptable response type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: not acceptable
                detail: Accept must allow one of application/json, ...
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v1/model:
    get:
      tags:
      - info
      summary: Bundle manifest summary and the backend that runs
      operationId: model_v1_model_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelInfo'
              example:
                name: default
                format_version: 1
                bundle: models/bundles/default
                template:
                  id: anny-default
                  num_verts: 13718
                garments:
                - knee_skirt
                - floor_dress
                num_output_points: 47911
                opset: 18
                onnxruntime_version_exported: 1.32.0
                training:
                  preset: cpu
                  variant: hybrid
                parity:
                  max_abs_points_m: 1.0e-06
                variants:
                  fp32: {}
                  int8:
                    cd_change: 0.004
                    speed_ratio: 2.1
                backend:
                  name: onnxruntime-cpu
                  runtime: onnxruntime 1.32.0
                  providers:
                  - CPUExecutionProvider
                  precision: fp32
                  intra_op_threads: 2
                engine:
                  variant: hybrid
                  precision: fp32
                  graph_set: fp32
                  concurrent: true
                  coverage: stable
                  patches: 8
                backends_available:
                  cpu: true
                  openvino: false
                  cuda: false
                  tensorrt: false
                ready: true
                warmup_s: 2.1
                concurrency:
                  setting: auto
                  lane_balance: 0.93
                  balanced_at: 0.7
                  concurrent_ms: 18.4
                  chosen: concurrent
                settings:
                  max_in_flight: 4
                service_version: 1.0.0
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v1/examples:
    get:
      tags:
      - info
      summary: Names of the example bodies shipped in the bundle
      operationId: examples_v1_examples_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Examples'
              example:
                examples:
                - walk_000
                - sit_000
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v1/examples/{name}:
    get:
      tags:
      - info
      summary: One example body, ready to post to /v1/clothe
      operationId: example_v1_examples__name__get
      parameters:
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      - name: format
        in: query
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Format
      responses:
        '200':
          description: 'posed vertices: JSON (a valid /v1/clothe body), raw float32 (Accept: application/octet-stream)
            or .npy'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ExampleBody'
              example:
                vertices:
                - - 0.01
                  - -0.02
                  - 0.95
                - '...'
                garment: knee_skirt
            application/octet-stream:
              schema:
                type: string
                format: binary
              description: little-endian float32 V x 3
            application/x-npy:
              schema:
                type: string
                format: binary
              description: float32 (V, 3)
        '404':
          description: no such example
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unknown example
                detail: 'no example ''x''; examples: walk_000'
        '406':
          description: no acceptable response type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: not acceptable
                detail: Accept must allow one of application/json, ...
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v1/templates:
    get:
      tags:
      - info
      summary: Body templates accepted (the bundle's and its adapters')
      operationId: templates_v1_templates_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Templates'
              example:
                default: anny-default
                templates:
                - name: anny-default
                  num_verts: 13718
                  num_faces: 27420
                  up: z
                  front: -y
                  units: m
                  adapter: false
                  template_id: anny-default
                - name: soma
                  num_verts: 18056
                  num_faces: 36108
                  up: z
                  front: -y
                  units: m
                  adapter: true
                  template_id: anny-default
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v1/clothe:
    post:
      tags:
      - clothe
      summary: Clothe one posed body
      operationId: clothe_v1_clothe_post
      responses:
        '200':
          description: the clothed point cloud
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Clothed'
              example:
                num_points: 3
                merged_points: 49311
                coverage_points: 0
                garment: knee_skirt
                selection: stable
                points:
                - - 0.012
                  - -0.101
                  - 1.02
                - - 0.2
                  - 0.05
                  - 0.61
                - - -0.11
                  - 0.2
                  - 0.55
                normals:
                - - 0.0
                  - -1.0
                  - 0.0
                - - 0.9
                  - 0.1
                  - -0.4
                - - -0.3
                  - 0.95
                  - 0.0
                labels:
                - 0
                - 1
                - 2
                frame:
                  root:
                  - 0.0
                  - 0.0
                  - 0.95
                  yaw_deg: 12.5
                timings_ms:
                  normalise: 0.4
                  vtransf: 21.0
                  pose_encoder: 60.2
                  shape_decoder: 310.5
                  generator: 40.1
                  merge: 0.9
                  select: 0.3
                  restore: 1.1
                  total: 436.0
            application/octet-stream:
              schema:
                type: string
                format: binary
              description: 'little-endian, per frame: points float32 (N, 3) | normals float32 (N, 3) | labels uint8
                (N,) = 25 N bytes; a batch''s frames follow each other, N per frame in X-Drape-Points'
            application/x-npy:
              schema:
                type: string
                format: binary
              description: float32 (N, 7) = x y z nx ny nz label
            model/ply:
              schema:
                type: string
                format: binary
              description: 'binary little-endian PLY: float x y z nx ny nz, uchar red green blue (label colour),
                uchar label'
            model/gltf-binary:
              schema:
                type: string
                format: binary
              description: 'glTF 2.0 .glb, one primitive of mode 0 (POINTS): POSITION, NORMAL, COLOR_0, _LABEL'
          headers:
            X-Drape-Points:
              schema:
                type: string
              description: points per frame (comma-separated for a batch)
            X-Drape-Coverage-Points:
              schema:
                type: string
              description: 'per frame, how many of the last points are the coverage rule''s (DRAPE_COVERAGE=stable):
                the points before them are the selection, same index same point from frame to frame'
            X-Drape-Layout:
              schema:
                type: string
              description: 'for application/octet-stream: points:float32[N,3];normals:float32[N,3];labels:uint8[N]'
            X-Drape-Garment:
              schema:
                type: string
              description: the garment as resolved
            Server-Timing:
              schema:
                type: string
              description: stage durations, ms
            X-Request-ID:
              schema:
                type: string
              description: request id (also in the logs)
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
        '406':
          description: no acceptable response type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: not acceptable
                detail: Accept must allow one of application/json, ...
        '413':
          description: body larger than DRAPE_MAX_BODY_BYTES
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: request too large
                detail: bodies are limited to 33554432 bytes (DRAPE_MAX_BODY_BYTES), Content-Length is 40000000
        '415':
          description: unsupported Content-Type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unsupported media type
                detail: Content-Type must be one of application/json, application/octet-stream, application/x-npy,
                  got 'text/csv'
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '503':
          description: busy (DRAPE_MAX_IN_FLIGHT reached) or not ready; see Retry-After
          headers:
            Retry-After:
              schema:
                type: integer
              description: seconds
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: busy
                detail: 4 requests in flight (DRAPE_MAX_IN_FLIGHT=4); retry after 1 s
      parameters:
      - name: garment
        in: query
        required: false
        schema:
          type: string
        description: 'binary bodies only: a garment name, or a JSON garment object ({"mix": ...})'
        example: knee_skirt
      - name: num_points
        in: query
        required: false
        schema:
          type: string
        description: 'binary bodies only: an integer, or ''all''; default: the bundle''s N'
        example: '20000'
      - name: selection
        in: query
        required: false
        schema:
          type: string
          enum:
          - stable
          - fps
        description: binary bodies only
      - name: template
        in: query
        required: false
        schema:
          type: string
        description: 'binary bodies only: the body''s template (an adapter''s name, GET /v1/templates); default:
          matched by the vertex count'
        example: soma
      - name: format
        in: query
        required: false
        schema:
          type: string
          enum:
          - json
          - bin
          - npy
          - ply
          - glb
        description: response format, overrides Accept
      - name: previous
        in: query
        required: false
        schema:
          type: boolean
        description: 'binary bodies to /v1/clothe only: the body holds 2 bodies, this frame''s vertices then the
          frame before''s (a motion bundle''s velocity)'
      - name: dt
        in: query
        required: false
        schema:
          type: number
        description: 'with previous=true: seconds between the two bodies (default: the bundle''s engine.motion_lag_s,
          else 1/30)'
        example: 0.0333
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/FrameInput'
            example:
              vertices:
              - - 0.01
                - -0.02
                - 0.95
              - - 0.02
                - -0.03
                - 0.96
              - '... V rows in all'
              garment: knee_skirt
              num_points: 20000
              selection: stable
          application/octet-stream:
            schema:
              type: string
              format: binary
            description: raw little-endian float32 vertices, V x 3 (12 bytes a vertex), no header; options as query
              parameters
          application/x-npy:
            schema:
              type: string
              format: binary
            description: one .npy array (np.save), float32 (V, 3)
  /v1/clothe/batch:
    post:
      tags:
      - clothe
      summary: Clothe several bodies in one batched inference
      operationId: clothe_batch_v1_clothe_batch_post
      responses:
        '200':
          description: the clothed point cloud of every frame
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/BatchResponse'
              example:
                frames:
                - num_points: 3
                  merged_points: 49311
                  coverage_points: 0
                  garment: knee_skirt
                  selection: stable
                  points:
                  - - 0.012
                    - -0.101
                    - 1.02
                  - - 0.2
                    - 0.05
                    - 0.61
                  - - -0.11
                    - 0.2
                    - 0.55
                  normals:
                  - - 0.0
                    - -1.0
                    - 0.0
                  - - 0.9
                    - 0.1
                    - -0.4
                  - - -0.3
                    - 0.95
                    - 0.0
                  labels:
                  - 0
                  - 1
                  - 2
                  frame:
                    root:
                    - 0.0
                    - 0.0
                    - 0.95
                    yaw_deg: 12.5
                  timings_ms:
                    normalise: 0.4
                    vtransf: 21.0
                    pose_encoder: 60.2
                    shape_decoder: 310.5
                    generator: 40.1
                    merge: 0.9
                    select: 0.3
                    restore: 1.1
                    total: 436.0
                timings_ms:
                  normalise: 0.4
                  vtransf: 21.0
                  pose_encoder: 60.2
                  shape_decoder: 310.5
                  generator: 40.1
                  merge: 0.9
                  select: 0.3
                  restore: 1.1
                  total: 436.0
            application/octet-stream:
              schema:
                type: string
                format: binary
              description: 'little-endian, per frame: points float32 (N, 3) | normals float32 (N, 3) | labels uint8
                (N,) = 25 N bytes; a batch''s frames follow each other, N per frame in X-Drape-Points'
            application/x-npy:
              schema:
                type: string
                format: binary
              description: float32 (N, 7) = x y z nx ny nz label; a batch (B, N, 7) (needs equal N)
          headers:
            X-Drape-Points:
              schema:
                type: string
              description: points per frame (comma-separated for a batch)
            X-Drape-Coverage-Points:
              schema:
                type: string
              description: 'per frame, how many of the last points are the coverage rule''s (DRAPE_COVERAGE=stable):
                the points before them are the selection, same index same point from frame to frame'
            X-Drape-Layout:
              schema:
                type: string
              description: 'for application/octet-stream: points:float32[N,3];normals:float32[N,3];labels:uint8[N]'
            X-Drape-Garment:
              schema:
                type: string
              description: the garment as resolved
            Server-Timing:
              schema:
                type: string
              description: stage durations, ms
            X-Request-ID:
              schema:
                type: string
              description: request id (also in the logs)
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
        '406':
          description: no acceptable response type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: not acceptable
                detail: Accept must allow one of application/json, ...
        '413':
          description: body larger than DRAPE_MAX_BODY_BYTES
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: request too large
                detail: bodies are limited to 33554432 bytes (DRAPE_MAX_BODY_BYTES), Content-Length is 40000000
        '415':
          description: unsupported Content-Type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unsupported media type
                detail: Content-Type must be one of application/json, application/octet-stream, application/x-npy,
                  got 'text/csv'
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '503':
          description: busy (DRAPE_MAX_IN_FLIGHT reached) or not ready; see Retry-After
          headers:
            Retry-After:
              schema:
                type: integer
              description: seconds
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: busy
                detail: 4 requests in flight (DRAPE_MAX_IN_FLIGHT=4); retry after 1 s
      parameters:
      - name: garment
        in: query
        required: false
        schema:
          type: string
        description: 'binary bodies only: a garment name, or a JSON garment object ({"mix": ...})'
        example: knee_skirt
      - name: num_points
        in: query
        required: false
        schema:
          type: string
        description: 'binary bodies only: an integer, or ''all''; default: the bundle''s N'
        example: '20000'
      - name: selection
        in: query
        required: false
        schema:
          type: string
          enum:
          - stable
          - fps
        description: binary bodies only
      - name: template
        in: query
        required: false
        schema:
          type: string
        description: 'binary bodies only: the body''s template (an adapter''s name, GET /v1/templates); default:
          matched by the vertex count'
        example: soma
      - name: format
        in: query
        required: false
        schema:
          type: string
          enum:
          - json
          - bin
          - npy
          - ply
          - glb
        description: response format, overrides Accept
      - name: previous
        in: query
        required: false
        schema:
          type: boolean
        description: 'binary bodies to /v1/clothe only: the body holds 2 bodies, this frame''s vertices then the
          frame before''s (a motion bundle''s velocity)'
      - name: dt
        in: query
        required: false
        schema:
          type: number
        description: 'with previous=true: seconds between the two bodies (default: the bundle''s engine.motion_lag_s,
          else 1/30)'
        example: 0.0333
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/BatchInput'
            example:
              frames:
              - vertices:
                - - 0.01
                  - -0.02
                  - 0.95
                - '...'
              - vertices:
                - - 0.05
                  - 0.0
                  - 0.95
                - '...'
              garment:
                mix:
                  knee_skirt: 0.5
                  floor_dress: 0.5
          application/octet-stream:
            schema:
              type: string
              format: binary
            description: raw little-endian float32 vertices, B x V x 3 (12 bytes a vertex), no header; options as
              query parameters
          application/x-npy:
            schema:
              type: string
              format: binary
            description: one .npy array (np.save), float32 (B, V, 3)
  /v2:
    get:
      tags:
      - oip
      summary: OIP server metadata
      operationId: server_meta_v2_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OipServerMeta'
              example:
                name: drape
                version: 1.0.0
                extensions:
                - binary_tensor_data
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v2/health/live:
    get:
      tags:
      - oip
      summary: OIP liveness
      operationId: live_v2_health_live_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OipLive'
              example:
                live: true
  /v2/health/ready:
    get:
      tags:
      - oip
      summary: OIP readiness (as /readyz)
      operationId: ready_v2_health_ready_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OipReady'
              example:
                ready: true
        '503':
          description: busy (DRAPE_MAX_IN_FLIGHT reached) or not ready; see Retry-After
          headers:
            Retry-After:
              description: seconds
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: not ready
                detail: warming up (first inference per garment)
  /v2/models/{model_name}:
    get:
      tags:
      - oip
      summary: OIP model metadata
      operationId: model_meta_v2_models__model_name__get
      parameters:
      - name: model_name
        in: path
        required: true
        schema:
          type: string
          title: Model Name
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OipModelMeta'
              example:
                name: drape
                versions:
                - '1'
                platform: drape_onnxruntime
                inputs:
                - name: vertices
                  datatype: FP32
                  shape:
                  - -1
                  - 13718
                  - 3
                outputs:
                - name: points
                  datatype: FP32
                  shape:
                  - -1
                  - -1
                  - 3
        '404':
          description: unknown model
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unknown model
                detail: unknown model 'x'; this server has 'drape'
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v2/models/{model_name}/versions/{version}:
    get:
      tags:
      - oip
      summary: OIP model metadata (versioned)
      operationId: model_meta_v_v2_models__model_name__versions__version__get
      parameters:
      - name: model_name
        in: path
        required: true
        schema:
          type: string
          title: Model Name
      - name: version
        in: path
        required: true
        schema:
          type: string
          title: Version
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OipModelMeta'
              example:
                name: drape
                versions:
                - '1'
                platform: drape_onnxruntime
                inputs:
                - name: vertices
                  datatype: FP32
                  shape:
                  - -1
                  - 13718
                  - 3
                outputs:
                - name: points
                  datatype: FP32
                  shape:
                  - -1
                  - -1
                  - 3
        '404':
          description: unknown model
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unknown model
                detail: unknown model 'x'; this server has 'drape'
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v2/models/{model_name}/ready:
    get:
      tags:
      - oip
      summary: OIP model readiness
      operationId: model_ready_v2_models__model_name__ready_get
      parameters:
      - name: model_name
        in: path
        required: true
        schema:
          type: string
          title: Model Name
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OipModelReady'
              example:
                name: drape
                ready: true
        '404':
          description: unknown model
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unknown model
                detail: unknown model 'x'; this server has 'drape'
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
  /v2/models/{model_name}/infer:
    post:
      tags:
      - oip
      summary: OIP inference (JSON or binary tensors)
      operationId: infer_route_v2_models__model_name__infer_post
      parameters:
      - name: model_name
        in: path
        required: true
        schema:
          type: string
          title: Model Name
      responses:
        '200':
          description: outputs points (B, N, 3) FP32, normals (B, N, 3) FP32, labels (B, N) UINT8
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OipResponse'
              example:
                model_name: drape
                model_version: '1'
                id: '42'
                outputs:
                - name: points
                  shape:
                  - 1
                  - 2
                  - 3
                  datatype: FP32
                  data:
                  - 0.0
                  - 0.1
                  - 1.0
                  - 0.2
                  - 0.0
                  - 0.9
                - name: labels
                  shape:
                  - 1
                  - 2
                  datatype: UINT8
                  data:
                  - 0
                  - 2
            application/octet-stream:
              schema:
                type: string
                format: binary
              description: 'binary outputs: JSON header then raw tensors (binary_data_size per output)'
          headers:
            Inference-Header-Content-Length:
              schema:
                type: integer
              description: 'with binary outputs: JSON header length'
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
        '413':
          description: body larger than DRAPE_MAX_BODY_BYTES
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: request too large
                detail: bodies are limited to 33554432 bytes (DRAPE_MAX_BODY_BYTES), Content-Length is 40000000
        '415':
          description: unsupported Content-Type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unsupported media type
                detail: Content-Type must be one of application/json, application/octet-stream, application/x-npy,
                  got 'text/csv'
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '503':
          description: busy (DRAPE_MAX_IN_FLIGHT reached) or not ready; see Retry-After
          headers:
            Retry-After:
              schema:
                type: integer
              description: seconds
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: busy
                detail: 4 requests in flight (DRAPE_MAX_IN_FLIGHT=4); retry after 1 s
        '404':
          description: unknown model
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unknown model
                detail: unknown model 'x'; this server has 'drape'
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/OipRequest'
            example:
              id: '42'
              parameters:
                garment: knee_skirt
                num_points: 20000
              inputs:
              - name: vertices
                shape:
                - 1
                - 13718
                - 3
                datatype: FP32
                data:
                - 0.01
                - -0.02
                - 0.95
              outputs:
              - name: points
              - name: labels
          application/octet-stream:
            schema:
              type: string
              format: binary
            description: 'binary tensor extension: the JSON request (its length in the Inference-Header-Content-Length
              header) followed by the raw little-endian tensors named with parameters.binary_data_size, in input
              order'
  /v2/models/{model_name}/versions/{version}/infer:
    post:
      tags:
      - oip
      summary: OIP inference (versioned)
      operationId: infer_route_v_v2_models__model_name__versions__version__infer_post
      parameters:
      - name: model_name
        in: path
        required: true
        schema:
          type: string
          title: Model Name
      - name: version
        in: path
        required: true
        schema:
          type: string
          title: Version
      responses:
        '200':
          description: outputs points (B, N, 3) FP32, normals (B, N, 3) FP32, labels (B, N) UINT8
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OipResponse'
              example:
                model_name: drape
                model_version: '1'
                id: '42'
                outputs:
                - name: points
                  shape:
                  - 1
                  - 2
                  - 3
                  datatype: FP32
                  data:
                  - 0.0
                  - 0.1
                  - 1.0
                  - 0.2
                  - 0.0
                  - 0.9
                - name: labels
                  shape:
                  - 1
                  - 2
                  datatype: UINT8
                  data:
                  - 0
                  - 2
            application/octet-stream:
              schema:
                type: string
                format: binary
              description: 'binary outputs: JSON header then raw tensors (binary_data_size per output)'
          headers:
            Inference-Header-Content-Length:
              schema:
                type: integer
              description: 'with binary outputs: JSON header length'
        '401':
          description: DRAPE_API_KEY is set and the bearer token is missing or wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unauthorized
                detail: 'this service needs ''Authorization: Bearer <API key>'''
        '413':
          description: body larger than DRAPE_MAX_BODY_BYTES
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: request too large
                detail: bodies are limited to 33554432 bytes (DRAPE_MAX_BODY_BYTES), Content-Length is 40000000
        '415':
          description: unsupported Content-Type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unsupported media type
                detail: Content-Type must be one of application/json, application/octet-stream, application/x-npy,
                  got 'text/csv'
        '422':
          description: 'malformed request: the detail says what was expected'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: invalid request
                detail: vertices must be (13718, 3) float32, got (100, 3)
        '503':
          description: busy (DRAPE_MAX_IN_FLIGHT reached) or not ready; see Retry-After
          headers:
            Retry-After:
              schema:
                type: integer
              description: seconds
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: busy
                detail: 4 requests in flight (DRAPE_MAX_IN_FLIGHT=4); retry after 1 s
        '404':
          description: unknown model
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
              example:
                error: unknown model
                detail: unknown model 'x'; this server has 'drape'
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/OipRequest'
            example:
              id: '42'
              parameters:
                garment: knee_skirt
                num_points: 20000
              inputs:
              - name: vertices
                shape:
                - 1
                - 13718
                - 3
                datatype: FP32
                data:
                - 0.01
                - -0.02
                - 0.95
              outputs:
              - name: points
              - name: labels
          application/octet-stream:
            schema:
              type: string
              format: binary
            description: 'binary tensor extension: the JSON request (its length in the Inference-Header-Content-Length
              header) followed by the raw little-endian tensors named with parameters.binary_data_size, in input
              order'
components:
  schemas:
    BatchInput:
      description: 'Several bodies in one request (``frames``), with defaults for the frames that name no garment,

        num_points or selection of their own.'
      example:
        frames:
        - vertices:
          - - 0.01
            - -0.02
            - 0.95
          - '...'
        - vertices:
          - - 0.05
            - 0.0
            - 0.95
          - '...'
        garment:
          mix:
            floor_dress: 0.5
            knee_skirt: 0.5
      properties:
        garment:
          anyOf:
          - type: string
          - $ref: '#/components/schemas/MixGarment'
          - $ref: '#/components/schemas/CodeGarment'
          - type: 'null'
          default: null
          description: 'a garment name, {"mix": {...}} or {"code": [...]}; default: the batch''s, else the bundle''s
            first garment'
          title: Garment
        num_points:
          anyOf:
          - type: integer
          - type: 'null'
          default: -1
          description: 'points returned after selection; absent: the batch''s, else the bundle''s default N; null:
            all merged points'
          title: Num Points
        selection:
          anyOf:
          - enum:
            - stable
            - fps
            type: string
          - type: 'null'
          default: null
          description: 'stable (default): the same subset every frame, index i = the same surface point; fps: farthest
            point sampling per frame'
          title: Selection
        frames:
          description: 1..DRAPE_MAX_BATCH frames; garment, num_points and selection here are the defaults of the
            frames without
          items:
            $ref: '#/components/schemas/FrameInput'
          title: Frames
          type: array
      required:
      - frames
      title: BatchInput
      type: object
    BatchResponse:
      properties:
        frames:
          items:
            $ref: '#/components/schemas/Clothed'
          title: Frames
          type: array
        timings_ms:
          additionalProperties:
            type: number
          title: Timings Ms
          type: object
      required:
      - frames
      - timings_ms
      title: BatchResponse
      type: object
    Clothed:
      properties:
        num_points:
          title: Num Points
          type: integer
        merged_points:
          description: points before selection
          title: Merged Points
          type: integer
        coverage_points:
          default: 0
          description: 'the last coverage_points points are the per-frame coverage rule''s (DRAPE_COVERAGE=stable,
            the default): loose-region body points the garment leaves bare this frame, label 1; the num_points -
            coverage_points before them are the selection, in its order'
          title: Coverage Points
          type: integer
        garment:
          title: Garment
          type: string
        selection:
          title: Selection
          type: string
        points:
          items:
            items:
              type: number
            type: array
          title: Points
          type: array
        normals:
          items:
            items:
              type: number
            type: array
          title: Normals
          type: array
        labels:
          description: 0 unclothed body, 1 deformed body, 2 generated garment
          items:
            type: integer
          title: Labels
          type: array
        frame:
          $ref: '#/components/schemas/FrameInfo'
        timings_ms:
          additionalProperties:
            type: number
          description: per stage (normalise, vtransf, pose_encoder, shape_decoder, generator, merge, select, restore,
            total)
          title: Timings Ms
          type: object
      required:
      - num_points
      - merged_points
      - garment
      - selection
      - points
      - normals
      - labels
      - frame
      - timings_ms
      title: Clothed
      type: object
    CodeGarment:
      properties:
        code:
          description: raw global garment code (Cg numbers, GET /v1/garments gives Cg)
          items:
            type: number
          title: Code
          type: array
        local_code:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          default: null
          description: (V, Cl) local code; default zeros
          title: Local Code
        cut_map:
          anyOf:
          - type: string
          - items:
              type: integer
            type: array
          - type: 'null'
          default: null
          description: 'a garment name or (P,) region ids 0..2; default: that of the garment with the nearest global
            code'
          title: Cut Map
        num_generated:
          anyOf:
          - type: integer
          - type: 'null'
          default: null
          description: 'generator points (rounded down to a multiple of the patch count); default: that garment''s'
          title: Num Generated
      required:
      - code
      title: CodeGarment
      type: object
    Error:
      description: Every 4xx/5xx body.
      example:
        detail: vertices must be (13718, 3) float32, got (100, 3)
        error: invalid request
      properties:
        error:
          description: what is wrong, short
          title: Error
          type: string
        detail:
          description: what was received and what was expected
          title: Detail
          type: string
      required:
      - error
      - detail
      title: Error
      type: object
    ExampleBody:
      properties:
        vertices:
          items:
            items:
              type: number
            type: array
          type: array
          title: Vertices
        canonical_vertices:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          title: Canonical Vertices
          description: the example body's rest pose (when the bundle has it)
        garment:
          anyOf:
          - type: string
          - type: 'null'
          title: Garment
      type: object
      required:
      - vertices
      - garment
      title: ExampleBody
      example:
        garment: knee_skirt
        vertices:
        - - 0.01
          - -0.02
          - 0.95
        - '...'
    Examples:
      properties:
        examples:
          items:
            type: string
          type: array
          title: Examples
      type: object
      required:
      - examples
      title: Examples
      example:
        examples:
        - walk_000
        - sit_000
    FrameInfo:
      properties:
        root:
          description: world position of the body root (removed before inference, restored after)
          items:
            type: number
          title: Root
          type: array
        yaw_deg:
          description: yaw of the body about the up axis (undone before inference)
          title: Yaw Deg
          type: number
      required:
      - root
      - yaw_deg
      title: FrameInfo
      type: object
    FrameInput:
      description: One body to clothe (world frame).
      example:
        garment: knee_skirt
        num_points: 20000
        selection: stable
        vertices:
        - - 0.01
          - -0.02
          - 0.95
        - - 0.02
          - -0.03
          - 0.96
        - '... V rows in all'
      properties:
        garment:
          anyOf:
          - type: string
          - $ref: '#/components/schemas/MixGarment'
          - $ref: '#/components/schemas/CodeGarment'
          - type: 'null'
          default: null
          description: 'a garment name, {"mix": {...}} or {"code": [...]}; default: the batch''s, else the bundle''s
            first garment'
          title: Garment
        num_points:
          anyOf:
          - type: integer
          - type: 'null'
          default: -1
          description: 'points returned after selection; absent: the batch''s, else the bundle''s default N; null:
            all merged points'
          title: Num Points
        selection:
          anyOf:
          - enum:
            - stable
            - fps
            type: string
          - type: 'null'
          default: null
          description: 'stable (default): the same subset every frame, index i = the same surface point; fps: farthest
            point sampling per frame'
          title: Selection
        vertices:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          default: null
          description: (V, 3) posed vertices, metres, template order
          title: Vertices
        pose:
          anyOf:
          - $ref: '#/components/schemas/Pose'
          - type: 'null'
          default: null
          description: 'instead of vertices: Anny rig parameters'
          title: Pose
        canonical_vertices:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          default: null
          description: '(V, 3) the same body in its rest pose (default: the bundle''s default body)'
          title: Canonical Vertices
        vtransf:
          anyOf:
          - items:
              items:
                items:
                  type: number
                type: array
              type: array
            type: array
          - type: 'null'
          default: null
          description: (V, 3, 3) local-to-world rotation per vertex; estimated from posed vs canonical when absent
          title: Vtransf
        template:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: 'the body''s template: an adapter''s name from GET /v1/templates (vertices, canonical_vertices
            and vtransf in its order, axes and units; the answer comes back in them); absent: the template whose
            vertex count matches'
          title: Template
        previous_vertices:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          default: null
          description: '(V, 3) the same body''s vertices in the frame before (same template), so that a motion bundle
            (GET /v1/model: engine.motion) sees how the body moves; a bundle with engine.motion_lag_s reads the
            body that many seconds before. Absent: a still pose. Other bundles ignore it'
          title: Previous Vertices
        dt:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          description: 'seconds from previous_vertices to this frame (default: the bundle''s engine.motion_lag_s,
            else 1/30)'
          title: Dt
      title: FrameInput
      type: object
    GarmentItem:
      properties:
        name:
          type: string
          title: Name
        index:
          type: integer
          title: Index
        description:
          type: string
          title: Description
        length:
          anyOf:
          - type: number
          - type: 'null'
          title: Length
        flare:
          anyOf:
          - type: number
          - type: 'null'
          title: Flare
        tightness:
          anyOf:
          - type: number
          - type: 'null'
          title: Tightness
        num_generated:
          type: integer
          minimum: 0.0
          title: Num Generated
        merged_points:
          type: integer
          title: Merged Points
        cut_map:
          additionalProperties:
            type: integer
          type: object
          title: Cut Map
      additionalProperties: false
      type: object
      required:
      - name
      - index
      - description
      - length
      - flare
      - tightness
      - num_generated
      - merged_points
      - cut_map
      title: GarmentItem
      description: 'A garment as the manifest declares it (:class:`drape.bundle_format.GarmentSpec`), plus what

        the service makes of it.'
    Garments:
      properties:
        default:
          anyOf:
          - type: string
          - type: 'null'
          title: Default
        garments:
          items:
            $ref: '#/components/schemas/GarmentItem'
          type: array
          title: Garments
        code:
          additionalProperties:
            type: integer
          type: object
          title: Code
        mix_rule:
          type: string
          title: Mix Rule
      type: object
      required:
      - default
      - garments
      - code
      - mix_rule
      title: Garments
      example:
        code:
          global_dim: 64
          local_dim: 32
        default: knee_skirt
        garments:
        - cut_map:
            deformed: 27900
            generated: 6771
            unclothed: 13240
          description: knee-length A-line skirt
          flare: 0.35
          index: 0
          length: 0.55
          merged_points: 41000
          name: knee_skirt
          num_generated: 4096
          tightness: 0.2
        mix_rule: 'weights are normalised to sum 1 and the codes interpolated; a body point is generated (region
          2) if it is region 2 for any garment with weight > 0, deformed if region 1 for any of them, else unclothed
          (the element-wise maximum of the cut maps); generator points: the largest num_generated among them'
    Health:
      properties:
        status:
          type: string
          const: alive
          title: Status
        uptime_s:
          type: number
          title: Uptime S
      type: object
      required:
      - status
      - uptime_s
      title: Health
      example:
        status: alive
        uptime_s: 12.3
    MixGarment:
      properties:
        mix:
          additionalProperties:
            type: number
          description: 'garment name -> weight >= 0 (normalised). weights are normalised to sum 1 and the codes
            interpolated; a body point is generated (region 2) if it is region 2 for any garment with weight > 0,
            deformed if region 1 for any of them, else unclothed (the element-wise maximum of the cut maps); generator
            points: the largest num_generated among them'
          title: Mix
          type: object
      required:
      - mix
      title: MixGarment
      type: object
    ModelInfo:
      properties:
        name:
          type: string
          title: Name
        format_version:
          type: integer
          title: Format Version
        bundle:
          type: string
          title: Bundle
        template:
          additionalProperties: true
          type: object
          title: Template
        garments:
          items:
            type: string
          type: array
          title: Garments
        num_output_points:
          type: integer
          title: Num Output Points
        opset:
          type: integer
          title: Opset
        onnxruntime_version_exported:
          anyOf:
          - type: string
          - type: 'null'
          title: Onnxruntime Version Exported
        training:
          additionalProperties: true
          type: object
          title: Training
        parity:
          additionalProperties: true
          type: object
          title: Parity
        variants:
          additionalProperties: true
          type: object
          title: Variants
        backend:
          additionalProperties: true
          type: object
          title: Backend
          description: 'the backend that runs: name, runtime, providers, precision, threads'
        engine:
          additionalProperties: true
          type: object
          title: Engine
        backends_available:
          additionalProperties:
            type: boolean
          type: object
          title: Backends Available
        ready:
          type: boolean
          title: Ready
        warmup_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Warmup S
        concurrency:
          additionalProperties: true
          type: object
          title: Concurrency
          description: 'how one inference runs its graphs: DRAPE_CONCURRENT''s setting, and with auto what was chosen
            (concurrent or sequential) from the measured balance of the two threads (lane_balance) and, below balanced_at,
            both modes timed (concurrent_ms, sequential_ms; trial_error where the trial failed and the first engine
            serves on)'
        settings:
          additionalProperties: true
          type: object
          title: Settings
        service_version:
          type: string
          title: Service Version
      type: object
      required:
      - name
      - format_version
      - bundle
      - template
      - garments
      - num_output_points
      - opset
      - onnxruntime_version_exported
      - training
      - parity
      - variants
      - backend
      - engine
      - backends_available
      - ready
      - warmup_s
      - concurrency
      - settings
      - service_version
      title: ModelInfo
      example:
        backend:
          intra_op_threads: 2
          name: onnxruntime-cpu
          precision: fp32
          providers:
          - CPUExecutionProvider
          runtime: onnxruntime 1.32.0
        backends_available:
          cpu: true
          cuda: false
          openvino: false
          tensorrt: false
        bundle: models/bundles/default
        concurrency:
          balanced_at: 0.7
          chosen: concurrent
          concurrent_ms: 18.4
          lane_balance: 0.93
          setting: auto
        engine:
          concurrent: true
          coverage: stable
          graph_set: fp32
          patches: 8
          precision: fp32
          variant: hybrid
        format_version: 1
        garments:
        - knee_skirt
        - floor_dress
        name: default
        num_output_points: 47911
        onnxruntime_version_exported: 1.32.0
        opset: 18
        parity:
          max_abs_points_m: 1.0e-06
        ready: true
        service_version: 1.0.0
        settings:
          max_in_flight: 4
        template:
          id: anny-default
          num_verts: 13718
        training:
          preset: cpu
          variant: hybrid
        variants:
          fp32: {}
          int8:
            cd_change: 0.004
            speed_ratio: 2.1
        warmup_s: 2.1
    OipLive:
      properties:
        live:
          type: boolean
          title: Live
      type: object
      required:
      - live
      title: OipLive
      example:
        live: true
    OipModelMeta:
      properties:
        name:
          type: string
          title: Name
        versions:
          items:
            type: string
          type: array
          title: Versions
        platform:
          type: string
          title: Platform
        inputs:
          items:
            $ref: '#/components/schemas/OipTensorMeta'
          type: array
          title: Inputs
        outputs:
          items:
            $ref: '#/components/schemas/OipTensorMeta'
          type: array
          title: Outputs
        parameters:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Parameters
      type: object
      required:
      - name
      - versions
      - platform
      - inputs
      - outputs
      title: OipModelMeta
      example:
        inputs:
        - datatype: FP32
          name: vertices
          shape:
          - -1
          - 13718
          - 3
        name: drape
        outputs:
        - datatype: FP32
          name: points
          shape:
          - -1
          - -1
          - 3
        platform: drape_onnxruntime
        versions:
        - '1'
    OipModelReady:
      properties:
        name:
          type: string
          title: Name
        ready:
          type: boolean
          title: Ready
      type: object
      required:
      - name
      - ready
      title: OipModelReady
      example:
        name: drape
        ready: true
    OipReady:
      properties:
        ready:
          type: boolean
          title: Ready
      type: object
      required:
      - ready
      title: OipReady
      example:
        ready: true
    OipRequest:
      example:
        id: '42'
        inputs:
        - data:
          - 0.01
          - -0.02
          - 0.95
          datatype: FP32
          name: vertices
          shape:
          - 1
          - 13718
          - 3
        outputs:
        - name: points
        - name: labels
        parameters:
          garment: knee_skirt
          num_points: 20000
      properties:
        id:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Id
        parameters:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          default: null
          description: garment, num_points, selection, binary_data_output
          title: Parameters
        inputs:
          items:
            $ref: '#/components/schemas/OipTensor'
          title: Inputs
          type: array
        outputs:
          anyOf:
          - items:
              $ref: '#/components/schemas/OipRequestOutput'
            type: array
          - type: 'null'
          default: null
          title: Outputs
      required:
      - inputs
      title: OipRequest
      type: object
    OipRequestOutput:
      properties:
        name:
          title: Name
          type: string
        parameters:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          default: null
          title: Parameters
      required:
      - name
      title: OipRequestOutput
      type: object
    OipResponse:
      example:
        id: '42'
        model_name: drape
        model_version: '1'
        outputs:
        - data:
          - 0.0
          - 0.1
          - 1.0
          - 0.2
          - 0.0
          - 0.9
          datatype: FP32
          name: points
          shape:
          - 1
          - 2
          - 3
        - data:
          - 0
          - 2
          datatype: UINT8
          name: labels
          shape:
          - 1
          - 2
      properties:
        model_name:
          title: Model Name
          type: string
        model_version:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Model Version
        id:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Id
        parameters:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          default: null
          title: Parameters
        outputs:
          items:
            $ref: '#/components/schemas/OipTensor'
          title: Outputs
          type: array
      required:
      - model_name
      - outputs
      title: OipResponse
      type: object
    OipServerMeta:
      properties:
        name:
          type: string
          title: Name
        version:
          type: string
          title: Version
        extensions:
          items:
            type: string
          type: array
          title: Extensions
      type: object
      required:
      - name
      - version
      - extensions
      title: OipServerMeta
      example:
        extensions:
        - binary_tensor_data
        name: drape
        version: 1.0.0
    OipTensor:
      properties:
        name:
          title: Name
          type: string
        shape:
          items:
            type: integer
          title: Shape
          type: array
        datatype:
          description: FP32, UINT8, BYTES, ...
          title: Datatype
          type: string
        parameters:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          default: null
          title: Parameters
        data:
          anyOf:
          - items: {}
            type: array
          - type: 'null'
          default: null
          description: row-major, flat or nested; absent with binary_data_size
          title: Data
      required:
      - name
      - shape
      - datatype
      title: OipTensor
      type: object
    OipTensorMeta:
      properties:
        name:
          type: string
          title: Name
        datatype:
          type: string
          title: Datatype
        shape:
          items:
            type: integer
          type: array
          title: Shape
      type: object
      required:
      - name
      - datatype
      - shape
      title: OipTensorMeta
    Pose:
      properties:
        rotations:
          anyOf:
          - additionalProperties:
              anyOf:
              - items:
                  type: number
                type: array
              - items:
                  items:
                    type: number
                  type: array
                type: array
            type: object
          - items:
              items:
                type: number
              type: array
            type: array
          - items:
              items:
                items:
                  type: number
                type: array
              type: array
            type: array
          description: 'per bone of Anny''s rig: a rotation vector [rx, ry, rz] (radians) or a 3x3 matrix, relative
            to the parent in world-aligned axes at the joint (Anny''s local-ref); {bone: rotation} or a list over
            all bones; the root''s is the global rotation'
          title: Rotations
        translation:
          default:
          - 0.0
          - 0.0
          - 0.0
          description: root translation, metres
          items:
            type: number
          title: Translation
          type: array
      title: Pose
      type: object
    Ready:
      properties:
        status:
          type: string
          const: ready
          title: Status
        bundle:
          type: string
          title: Bundle
        warmup_s:
          type: number
          title: Warmup S
      type: object
      required:
      - status
      - bundle
      - warmup_s
      title: Ready
      example:
        bundle: default
        status: ready
        warmup_s: 2.1
    Template:
      properties:
        id:
          type: string
          title: Id
        num_verts:
          type: integer
          title: Num Verts
        num_faces:
          type: integer
          title: Num Faces
        num_points:
          type: integer
          title: Num Points
        units:
          type: string
          title: Units
        up_axis:
          type: string
          title: Up Axis
        front_axis:
          type: string
          title: Front Axis
        left_axis:
          anyOf:
          - type: string
          - type: 'null'
          title: Left Axis
        vertex_order:
          type: string
          title: Vertex Order
        has_skinning:
          type: boolean
          title: Has Skinning
        pose_input:
          type: boolean
          title: Pose Input
        pose_input_note:
          anyOf:
          - type: string
          - type: 'null'
          title: Pose Input Note
        bones:
          items:
            type: string
          type: array
          title: Bones
      type: object
      required:
      - id
      - num_verts
      - num_faces
      - num_points
      - units
      - up_axis
      - front_axis
      - left_axis
      - vertex_order
      - has_skinning
      - pose_input
      - pose_input_note
      - bones
      title: Template
      example:
        bones:
        - root
        - pelvis.L
        - '...'
        front_axis: -y
        has_skinning: true
        id: anny-default
        left_axis: +x
        num_faces: 27420
        num_points: 47911
        num_verts: 13718
        pose_input: true
        units: m
        up_axis: +z
        vertex_order: the rows of the bundle's template.npz 'verts' (the canonical mesh served as PLY)
    TemplateEntry:
      properties:
        name:
          type: string
          title: Name
        num_verts:
          type: integer
          title: Num Verts
        num_faces:
          anyOf:
          - type: integer
          - type: 'null'
          title: Num Faces
        up:
          type: string
          title: Up
        front:
          type: string
          title: Front
        units:
          type: string
          title: Units
        adapter:
          type: boolean
          title: Adapter
        template_id:
          type: string
          title: Template Id
      type: object
      required:
      - name
      - num_verts
      - num_faces
      - up
      - front
      - units
      - adapter
      - template_id
      title: TemplateEntry
    Templates:
      properties:
        default:
          type: string
          title: Default
        templates:
          items:
            $ref: '#/components/schemas/TemplateEntry'
          type: array
          title: Templates
      type: object
      required:
      - default
      - templates
      title: Templates
      description: 'GET /v1/templates: the bundle''s own template and every verified adapter.'
      example:
        default: anny-default
        templates:
        - adapter: false
          front: -y
          name: anny-default
          num_faces: 27420
          num_verts: 13718
          template_id: anny-default
          units: m
          up: z
        - adapter: true
          front: -y
          name: soma
          num_faces: 36108
          num_verts: 18056
          template_id: anny-default
          units: m
          up: z
tags:
- name: clothe
  description: Clothe posed bodies (one frame, a batch; the WebSocket `/v1/stream` is described in docs/SERVICE.md)
- name: info
  description: Garments, body template, model bundle, example bodies
- name: oip
  description: Open Inference Protocol (KServe v2) facade, JSON and binary tensors
- name: ops
  description: Probes and metrics
