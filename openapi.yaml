# The marloc API contract. Generated from service/api by `python -m service.api.openapi --write`;
# do not edit by hand (a test asserts the running app serves exactly this document).
openapi: 3.1.0
info:
  title: marloc
  summary: 'Map-free visual positioning for AR: VIO-posed frame batches -> ECEF / ENU / GeoPose.'
  description: 'Frames and axes: a pose named `b_from_a` maps points from frame a to frame b (x_b = R x_a + t);
    quaternions are [qw, qx, qy, qz] unless a field says otherwise; camera axes are OpenCV''s (x right, y down,
    z forward) unless a field says otherwise; heights are above the WGS84 ellipsoid. Errors are RFC 9457 problem
    documents with a stable `type`. Asynchronous job results live in memory for the server''s job TTL (default 3600
    s, stated in every 202 answer as `result_ttl_s`) after the job finishes, and do not survive a restart.'
  version: 1.0.0
paths:
  /healthz:
    get:
      tags:
      - health
      summary: Liveness
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
  /readyz:
    get:
      tags:
      - health
      summary: 'Readiness: models loaded, cache open'
      description: '200 when ready, else 503; the same JSON shape for everyone. Workers'' errors and the cache''s
        error text

        (file paths, exception text) are shown only to an admin key (or in keyless development mode); other callers

        get ``last_error`` redacted to whether there was one, and the store check of the last

        :data:`STORE_CHECK_TTL_S` seconds.'
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Readiness'
        '503':
          description: Not ready
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Readiness'
  /metrics:
    get:
      tags:
      - health
      summary: Prometheus metrics (text format 0.0.4)
      description: 'Per-identity series (``marloc_key_*`` by ``identity``) only for an admin key (or key-less development

        mode); anonymous scrapes get them summed over identities.'
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Successful Response
          content:
            text/plain:
              schema:
                type: string
  /v1/localize:
    post:
      tags:
      - localize
      summary: Localize one batch of posed frames (synchronous)
      operationId: localize_v1_localize_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/LocalizeRequest'
          multipart/form-data:
            schema:
              properties:
                request:
                  type: string
                  description: The LocalizeRequest as JSON; frames name their part in image_part.
              additionalProperties:
                type: string
                format: binary
              type: object
              required:
              - request
            encoding:
              request:
                contentType: application/json
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/LocalizeResult'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '429':
          description: 'Rate limited: this key identity''s batches per second, batches in flight, or crash back-off
            (problem type rate-limited; Retry-After in seconds)'
          headers:
            Retry-After:
              description: Seconds to wait
              schema:
                type: integer
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
      security:
      - apiKey: []
  /v1/localize/jobs:
    post:
      tags:
      - localize
      summary: Localize one batch asynchronously
      operationId: localize_job_v1_localize_jobs_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/LocalizeRequest'
          multipart/form-data:
            schema:
              properties:
                request:
                  type: string
                  description: The LocalizeRequest as JSON; frames name their part in image_part.
              additionalProperties:
                type: string
                format: binary
              type: object
              required:
              - request
            encoding:
              request:
                contentType: application/json
        required: true
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobAccepted'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '429':
          description: 'Rate limited: this key identity''s batches per second, batches in flight, or crash back-off
            (problem type rate-limited; Retry-After in seconds)'
          headers:
            Retry-After:
              description: Seconds to wait
              schema:
                type: integer
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
      security:
      - apiKey: []
  /v1/localize/jobs/{job_id}:
    get:
      tags:
      - localize
      summary: State and result of an asynchronous localization
      operationId: get_localize_job_v1_localize_jobs__job_id__get
      security:
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/LocalizeJob'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
  /scrs/geopose:
    post:
      tags:
      - oscp
      summary: 'OSCP GeoPose Protocol: localize one image (GeoPoseReq -> GeoPoseResp)'
      description: 'Accepts GPP requests as the OpenArCloud reference clients send them (Python and JavaScript):
        `sensorReadings` as a list (protocol text) or as an object with `cameraReadings` / `geolocationReadings`;
        camera `params` in the reading or in its sensor; JPG, PNG, raw RGBA32 or GRAY8 pixels (decoded by content);
        `Accept: application/vnd.oscp+json;version=2.0;` is fine. The geolocation reading is the position prior
        (`accuracy` <= 0 means unknown: 50 m). The answer carries exactly the protocol''s keys; `geopose.quaternion`
        {x, y, z, w} is the camera (or rig) body frame (x forward, y left, z up) in the local ENU at `geopose.position`;
        `accuracy` = 1-sigma radii (m, degrees). A request that cannot be localized is a 422 `not-localized` problem
        with the reason, never a fallback pose.'
      operationId: geopose_scrs_geopose_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/GeoPoseRequest'
          application/vnd.oscp+json:
            schema:
              $ref: '#/components/schemas/GeoPoseRequest'
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/GeoPoseResponse'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '429':
          description: 'Rate limited: this key identity''s batches per second, batches in flight, or crash back-off
            (problem type rate-limited; Retry-After in seconds)'
          headers:
            Retry-After:
              description: Seconds to wait
              schema:
                type: integer
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
      security:
      - apiKey: []
  /v1/admin/references:
    post:
      tags:
      - admin
      summary: Upload one posed, geo-registered reference image
      operationId: upload_reference_v1_admin_references_post
      security:
      - apiKey: []
      responses:
        '201':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ReferenceOut'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/ReferenceUpload'
          multipart/form-data:
            schema:
              type: object
              required:
              - metadata
              - image
              properties:
                metadata:
                  type: string
                  description: ReferenceUpload as JSON (without image_base64).
                image:
                  type: string
                  format: binary
                  description: The JPEG/PNG image.
            encoding:
              metadata:
                contentType: application/json
    get:
      tags:
      - admin
      summary: List references, all or inside a bbox or a radius (nearest first)
      operationId: list_references_v1_admin_references_get
      security:
      - apiKey: []
      parameters:
      - name: bbox
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: min_lon,min_lat,max_lon,max_lat (degrees)
          title: Bbox
        description: min_lon,min_lat,max_lon,max_lat (degrees)
      - name: lat
        in: query
        required: false
        schema:
          anyOf:
          - type: number
            maximum: 90
            minimum: -90
          - type: 'null'
          description: Centre latitude for a radius query (degrees)
          title: Lat
        description: Centre latitude for a radius query (degrees)
      - name: lon
        in: query
        required: false
        schema:
          anyOf:
          - type: number
            maximum: 180
            minimum: -180
          - type: 'null'
          description: Centre longitude (degrees)
          title: Lon
        description: Centre longitude (degrees)
      - name: radius_m
        in: query
        required: false
        schema:
          anyOf:
          - type: number
            maximum: 20000000.0
            minimum: 0
          - type: 'null'
          description: Radius (metres)
          title: Radius M
        description: Radius (metres)
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 1000
          minimum: 1
          default: 100
          title: Limit
      - name: offset
        in: query
        required: false
        schema:
          type: integer
          maximum: 10000000
          minimum: 0
          default: 0
          title: Offset
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ReferenceList'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
  /v1/admin/references/batch:
    post:
      tags:
      - admin
      summary: Upload many references; each item is accepted or refused on its own
      operationId: upload_batch_v1_admin_references_batch_post
      requestBody:
        content:
          application/json:
            schema:
              properties:
                references:
                  items:
                    $ref: '#/components/schemas/ReferenceUpload'
                  type: array
                  maxItems: 1000
              additionalProperties: false
              type: object
              required:
              - references
          multipart/form-data:
            schema:
              properties:
                manifest:
                  type: string
                  description: JSON array of ReferenceUpload, each naming its image_part.
              additionalProperties:
                type: string
                format: binary
              type: object
              required:
              - manifest
            encoding:
              manifest:
                contentType: application/json
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/BatchUploadResult'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
      security:
      - apiKey: []
  /v1/admin/references/{ref_id}:
    get:
      tags:
      - admin
      summary: One reference
      operationId: get_reference_v1_admin_references__ref_id__get
      security:
      - apiKey: []
      parameters:
      - name: ref_id
        in: path
        required: true
        schema:
          type: string
          title: Ref Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ReferenceOut'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
    delete:
      tags:
      - admin
      summary: Delete a reference
      operationId: delete_reference_v1_admin_references__ref_id__delete
      security:
      - apiKey: []
      parameters:
      - name: ref_id
        in: path
        required: true
        schema:
          type: string
          title: Ref Id
      responses:
        '204':
          description: Deleted
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
  /v1/admin/imports/mapillary:
    post:
      tags:
      - admin
      summary: Start importing Mapillary images of a bbox (asynchronous)
      operationId: import_mapillary_v1_admin_imports_mapillary_post
      requestBody:
        content:
          application/json:
            schema:
              properties:
                bbox:
                  items:
                    type: number
                  type: array
                  maxItems: 4
                  minItems: 4
                  title: Bbox
                  description: '[min_lon, min_lat, max_lon, max_lat], degrees (Mapillary order).'
                access_token:
                  anyOf:
                  - type: string
                    maxLength: 512
                    minLength: 1
                  - type: 'null'
                  title: Access Token
                  description: 'Mapillary client token for this job (never stored, sent to the configured Graph
                    API host only); default: the server''s MARLOC_MAPILLARY_TOKEN.'
                limit:
                  type: integer
                  maximum: 2000.0
                  minimum: 1.0
                  title: Limit
                  description: At most this many images.
                  default: 200
                thumb_size:
                  type: integer
                  enum:
                  - 256
                  - 1024
                  - 2048
                  title: Thumb Size
                  description: Thumbnail size to fetch.
                  default: 1024
              additionalProperties: false
              type: object
              required:
              - bbox
              title: MapillaryImportRequest
              description: Import the Mapillary images in a bounding box (Graph API v4) into the reference cache.
        required: true
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobAccepted'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Too many imports running (imports-saturated, Retry-After set) or not ready
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
      security:
      - apiKey: []
  /v1/admin/imports/{job_id}:
    get:
      tags:
      - admin
      summary: Progress and outcome of an import job
      operationId: get_import_v1_admin_imports__job_id__get
      security:
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ImportJob'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
    delete:
      tags:
      - admin
      summary: Cancel an import job
      description: The job becomes `cancelled` at once; its importer stops before the next image (images already
        stored stay, each one whole). Cancelling a cancelled job answers it again; a job that already succeeded
        or failed answers 409 `conflict`.
      operationId: cancel_import_v1_admin_imports__job_id__delete
      security:
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ImportJob'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '409':
          description: The job already finished
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
  /v1/admin/coverage:
    get:
      tags:
      - admin
      summary: 'Reference coverage: areas and one area''s references'
      operationId: get_coverage_v1_admin_coverage_get
      security:
      - apiKey: []
      parameters:
      - name: lat
        in: query
        required: false
        schema:
          anyOf:
          - type: number
            maximum: 90
            minimum: -90
          - type: 'null'
          description: 'Centre latitude (default: the busiest area).'
          title: Lat
        description: 'Centre latitude (default: the busiest area).'
      - name: lon
        in: query
        required: false
        schema:
          anyOf:
          - type: number
            maximum: 180
            minimum: -180
          - type: 'null'
          title: Lon
      - name: radius_m
        in: query
        required: false
        schema:
          type: number
          maximum: 50000
          exclusiveMinimum: 0
          default: 500.0
          title: Radius M
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 10000
          minimum: 1
          default: 2000
          title: Limit
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Coverage'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
  /v1/admin/traffic:
    get:
      tags:
      - admin
      summary: Recent batches (metadata only, newest first)
      operationId: get_traffic_v1_admin_traffic_get
      security:
      - apiKey: []
      parameters:
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 10000
          minimum: 1
          default: 100
          title: Limit
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/TrafficList'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
  /v1/admin/traffic/{batch_id}:
    get:
      tags:
      - admin
      summary: One recent batch with its frames
      operationId: get_batch_v1_admin_traffic__batch_id__get
      security:
      - apiKey: []
      parameters:
      - name: batch_id
        in: path
        required: true
        schema:
          type: string
          title: Batch Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/BatchDetail'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
  /v1/admin/operations:
    get:
      tags:
      - admin
      summary: Workers, queue, imports, config, last hour
      operationId: get_operations_v1_admin_operations_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Operations'
        '400':
          description: Malformed body
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '401':
          description: Missing or unknown API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '403':
          description: The key may not use this route
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '404':
          description: No such resource (or an expired job)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '422':
          description: Invalid input (problem type names the kind)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
        '503':
          description: Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDetails'
      security:
      - apiKey: []
components:
  schemas:
    Accuracy:
      properties:
        position_m:
          anyOf:
          - type: number
          - type: 'null'
          title: Position M
          description: Radius (metres) that holds the true camera-position error with 68 % probability.
        orientation_deg:
          anyOf:
          - type: number
          - type: 'null'
          title: Orientation Deg
          description: Angle (degrees) that holds the true rotation error with 68 % probability.
      additionalProperties: false
      type: object
      title: Accuracy
      description: Stated accuracy of a claimed frame as 68 % radii (as ARCore's horizontal accuracy, but in 3D).
    ArCoreGeospatialPose:
      properties:
        latitude:
          type: number
          title: Latitude
          description: Degrees (WGS84).
        longitude:
          type: number
          title: Longitude
          description: Degrees (WGS84).
        altitude:
          type: number
          title: Altitude
          description: Metres above the WGS84 ellipsoid.
        eus_quaternion_xyzw:
          items:
            type: number
          type: array
          maxItems: 4
          minItems: 4
          title: Eus Quaternion Xyzw
          description: eus_from_glcam as [x, y, z, w] (ARCore's getEastUpSouthQuaternion order).
      additionalProperties: false
      type: object
      required:
      - latitude
      - longitude
      - altitude
      - eus_quaternion_xyzw
      title: ArCoreGeospatialPose
      description: 'ARCore Geospatial style pose: WGS84 degrees, altitude above the ellipsoid, and the East-Up-South

        orientation of the camera with **OpenGL camera axes** (x right, y up, -z forward) in the local EUS frame

        at

        the camera position.'
    BatchCounts:
      properties:
        localized:
          type: integer
          title: Localized
        propagated:
          type: integer
          title: Propagated
        failed:
          type: integer
          title: Failed
      additionalProperties: false
      type: object
      required:
      - localized
      - propagated
      - failed
      title: BatchCounts
    BatchDetail:
      properties:
        batch_id:
          type: string
          title: Batch Id
        time:
          type: number
          title: Time
          description: Arrival, Unix seconds.
        identity:
          type: string
          title: Identity
          description: The key identity (never the key).
        device_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Device Id
        query_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Query Id
        http_status:
          type: integer
          title: Http Status
        status:
          anyOf:
          - type: string
          - type: 'null'
          title: Status
        reason:
          type: string
          title: Reason
          default: ''
        num_frames:
          type: integer
          title: Num Frames
        counts:
          $ref: '#/components/schemas/BatchCounts'
        failed_reasons:
          additionalProperties:
            type: integer
          type: object
          title: Failed Reasons
        latency_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Latency S
          description: Arrival to answer (the answer's timings.total).
        timings:
          additionalProperties:
            type: number
          type: object
          title: Timings
          description: Per-stage seconds, as in the answer.
        enu_origin:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Enu Origin
        config_hash:
          type: string
          title: Config Hash
          default: ''
        frames:
          items:
            $ref: '#/components/schemas/BatchFrame'
          type: array
          title: Frames
        references_used:
          items:
            $ref: '#/components/schemas/BatchReference'
          type: array
          title: References Used
      additionalProperties: false
      type: object
      required:
      - batch_id
      - time
      - identity
      - http_status
      - num_frames
      - counts
      - failed_reasons
      - timings
      - frames
      - references_used
      title: BatchDetail
    BatchFrame:
      properties:
        image_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Image Id
        status:
          type: string
          title: Status
        reason:
          type: string
          title: Reason
          default: ''
        num_inliers:
          type: integer
          title: Num Inliers
          default: 0
        position:
          anyOf:
          - $ref: '#/components/schemas/LatLonH'
          - type: 'null'
        accuracy:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Accuracy
        view_enu:
          anyOf:
          - items:
              type: number
            type: array
          - type: 'null'
          title: View Enu
          description: Camera +z in the batch's ENU frame.
      additionalProperties: false
      type: object
      required:
      - image_id
      - status
      title: BatchFrame
    BatchReference:
      properties:
        id:
          anyOf:
          - type: string
          - type: 'null'
          title: Id
        source_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Source Id
        source:
          anyOf:
          - type: string
          - type: 'null'
          title: Source
        num_inliers:
          anyOf:
          - type: integer
          - type: 'null'
          title: Num Inliers
        position:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Position
      additionalProperties: false
      type: object
      required:
      - id
      title: BatchReference
    BatchSummary:
      properties:
        batch_id:
          type: string
          title: Batch Id
        time:
          type: number
          title: Time
          description: Arrival, Unix seconds.
        identity:
          type: string
          title: Identity
          description: The key identity (never the key).
        device_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Device Id
        query_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Query Id
        http_status:
          type: integer
          title: Http Status
        status:
          anyOf:
          - type: string
          - type: 'null'
          title: Status
        reason:
          type: string
          title: Reason
          default: ''
        num_frames:
          type: integer
          title: Num Frames
        counts:
          $ref: '#/components/schemas/BatchCounts'
        failed_reasons:
          additionalProperties:
            type: integer
          type: object
          title: Failed Reasons
        latency_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Latency S
          description: Arrival to answer (the answer's timings.total).
        timings:
          additionalProperties:
            type: number
          type: object
          title: Timings
          description: Per-stage seconds, as in the answer.
        enu_origin:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Enu Origin
        config_hash:
          type: string
          title: Config Hash
          default: ''
      additionalProperties: false
      type: object
      required:
      - batch_id
      - time
      - identity
      - http_status
      - num_frames
      - counts
      - failed_reasons
      - timings
      title: BatchSummary
      description: One recent batch (metadata only, never images).
    BatchUploadItem:
      properties:
        index:
          type: integer
          title: Index
        source_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Source Id
        id:
          anyOf:
          - type: string
          - type: 'null'
          title: Id
          description: Stored reference id (when accepted).
        error:
          anyOf:
          - $ref: '#/components/schemas/ProblemDetails'
          - type: 'null'
          description: Why this item was refused.
      additionalProperties: false
      type: object
      required:
      - index
      title: BatchUploadItem
    BatchUploadResult:
      properties:
        accepted:
          type: integer
          title: Accepted
        rejected:
          type: integer
          title: Rejected
        items:
          items:
            $ref: '#/components/schemas/BatchUploadItem'
          type: array
          title: Items
      additionalProperties: false
      type: object
      required:
      - accepted
      - rejected
      - items
      title: BatchUploadResult
      description: 'Per-item outcome of a batch upload: items are independent (a refused item does not undo the
        others).'
    Continuity:
      properties:
        device_id:
          type: string
          title: Device Id
        prior_source:
          type: string
          enum:
          - request
          - previous_batch
          - none
          title: Prior Source
          description: Where the reference-search prior came from.
        previous_batch_age_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Previous Batch Age S
          description: Seconds since that device's last answer.
        change_from_previous_m:
          anyOf:
          - type: number
          - type: 'null'
          title: Change From Previous M
          description: 'How far this answer''s ecef_from_device moves the device frame''s origin-of-first-frame
            compared with the previous answer (metres): VIO drift plus error; large values mean a jump.'
        change_from_previous_deg:
          anyOf:
          - type: number
          - type: 'null'
          title: Change From Previous Deg
          description: Rotation between this and the previous ecef_from_device (degrees).
        answered_on_own_evidence:
          type: boolean
          title: Answered On Own Evidence
          description: 'Always true: the poses come from this batch''s own correspondences.'
        note:
          type: string
          title: Note
          default: ''
      additionalProperties: false
      type: object
      required:
      - device_id
      - prior_source
      - answered_on_own_evidence
      title: Continuity
      description: 'What the service used from the same device''s previous batches. Each batch is still answered
        on its own

        evidence: poses are never copied from a previous batch.'
    Coverage:
      properties:
        origin:
          $ref: '#/components/schemas/LatLonH'
        radius_m:
          type: number
          title: Radius M
        total:
          type: integer
          title: Total
          description: References in the cache.
        scanned:
          type: integer
          title: Scanned
          description: References read to build the areas.
        scan_truncated:
          type: boolean
          title: Scan Truncated
        areas:
          items:
            $ref: '#/components/schemas/CoverageArea'
          type: array
          title: Areas
        sources:
          items:
            $ref: '#/components/schemas/SourceCount'
          type: array
          title: Sources
        references:
          items:
            $ref: '#/components/schemas/CoverageReference'
          type: array
          title: References
        truncated:
          type: boolean
          title: Truncated
          description: More references lie within radius_m than ``limit``.
        tiles:
          anyOf:
          - $ref: '#/components/schemas/Tiles'
          - type: 'null'
          description: Map background, only when the operator configured one.
      additionalProperties: false
      type: object
      required:
      - origin
      - radius_m
      - total
      - scanned
      - scan_truncated
      - areas
      - sources
      - references
      - truncated
      title: Coverage
      description: 'References grouped into areas (grid cells about ``MARLOC`` reference-area wide) and the references
        within

        ``radius_m`` of ``origin`` (the chosen centre, else the area with most references).'
    CoverageArea:
      properties:
        lat:
          type: number
          title: Lat
          description: Mean latitude of the area's references (deg).
        lon:
          type: number
          title: Lon
        h:
          type: number
          title: H
        count:
          type: integer
          title: Count
      additionalProperties: false
      type: object
      required:
      - lat
      - lon
      - h
      - count
      title: CoverageArea
    CoverageReference:
      properties:
        id:
          type: string
          title: Id
        source:
          type: string
          title: Source
          description: 'Import source: ``upload`` | ``mapillary``.'
        source_id:
          type: string
          title: Source Id
        lat:
          type: number
          title: Lat
        lon:
          type: number
          title: Lon
        h:
          type: number
          title: H
        enu:
          items:
            type: number
          type: array
          title: Enu
          description: '[e, n, u] metres in the ENU frame at ``origin``.'
        view_enu:
          items:
            type: number
          type: array
          title: View Enu
          description: Viewing direction (camera +z) as a unit [e, n, u] vector.
        captured_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Captured At
          description: Capture time, Unix seconds.
        attribution:
          additionalProperties: true
          type: object
          title: Attribution
          description: creator, license, url, ... as stored.
      additionalProperties: false
      type: object
      required:
      - id
      - source
      - source_id
      - lat
      - lon
      - h
      - enu
      - view_enu
      - attribution
      title: CoverageReference
    EnuOrigin:
      properties:
        lat:
          type: number
          maximum: 90.0
          minimum: -90.0
          title: Lat
          description: Latitude, degrees (WGS84).
        lon:
          type: number
          maximum: 180.0
          minimum: -180.0
          title: Lon
          description: Longitude, degrees (WGS84).
        h:
          type: number
          maximum: 1000000.0
          minimum: -100000.0
          title: H
          description: Height above the WGS84 ellipsoid, metres (not sea level).
        source:
          type: string
          enum:
          - request
          - best_reference
          - references_centroid
          title: Source
          description: '``request``: as asked; ``best_reference``: position of the reference image with most inliers;
            ``references_centroid``: centre of the candidate references (when nothing localized).'
      additionalProperties: false
      type: object
      required:
      - lat
      - lon
      - h
      - source
      title: EnuOrigin
      description: Origin of the ENU frame (east, north, up) of every ``enu_from_*`` field of this response.
    FrameOut:
      properties:
        image_id:
          type: string
          title: Image Id
        status:
          type: string
          title: Status
          description: '``localized`` (own PnP support) or ``propagated`` (placed through the batch alignment and
            its VIO pose) are claims; every other value (e.g. ``no_neighbour``, ``too_few_triangulated``, ``no_candidates``,
            ``too_few_inliers``, ``batch_not_localized``) is the reason the frame is not localized. Clients must
            treat unknown values as not localized.'
        reason:
          type: string
          title: Reason
          default: ''
        num_inliers:
          type: integer
          title: Num Inliers
          description: This frame's own PnP inliers (0 when propagated or not localized).
        ecef_from_cam:
          anyOf:
          - $ref: '#/components/schemas/Pose'
          - type: 'null'
          description: Camera-to-ECEF (t = camera centre in ECEF, metres), OpenCV camera axes (x right, y down,
            z forward).
        enu_from_cam:
          anyOf:
          - $ref: '#/components/schemas/Pose'
          - type: 'null'
          description: Camera-to-ENU at the response's ``enu_origin`` (t = camera centre in that ENU, metres), OpenCV
            camera axes.
        geopose:
          anyOf:
          - $ref: '#/components/schemas/GeoPose'
          - type: 'null'
        arcore:
          anyOf:
          - $ref: '#/components/schemas/ArCoreGeospatialPose'
          - type: 'null'
        accuracy:
          anyOf:
          - $ref: '#/components/schemas/Accuracy'
          - type: 'null'
      additionalProperties: false
      type: object
      required:
      - image_id
      - status
      - num_inliers
      title: FrameOut
      description: The answer for one frame. Pose fields are null unless ``status`` is ``localized`` or ``propagated``.
    GeoPose:
      properties:
        position:
          $ref: '#/components/schemas/Geodetic'
        quaternion:
          $ref: '#/components/schemas/GeoPoseQuaternion'
          description: enu_at_position_from_body, order x, y, z, w.
      additionalProperties: false
      type: object
      required:
      - position
      - quaternion
      title: GeoPose
      description: 'OSCP / OpenVPS GeoPose of the camera: position, and the orientation of the camera **body frame**

        (x forward, y left, z up) in the local ENU frame **at that position**.'
    GeoPoseQuaternion:
      properties:
        x:
          type: number
          title: X
        y:
          type: number
          title: Y
        z:
          type: number
          title: Z
        w:
          type: number
          title: W
      additionalProperties: false
      type: object
      required:
      - x
      - y
      - z
      - w
      title: GeoPoseQuaternion
      description: OSCP GeoPose quaternion, order x, y, z, w.
    GeoPoseResponse:
      properties:
        type:
          type: string
          title: Type
          default: geopose
        id:
          type: string
          title: Id
          description: The request's id.
        timestamp:
          type: number
          title: Timestamp
          description: Milliseconds since the Unix epoch (when the answer was made).
        accuracy:
          $ref: '#/components/schemas/GppAccuracy'
        geopose:
          $ref: '#/components/schemas/GppGeoPose'
      additionalProperties: false
      type: object
      required:
      - id
      - timestamp
      - accuracy
      - geopose
      title: GeoPoseResponse
      description: 'A GPP answer (``GeoPoseResp``): exactly the protocol''s keys.'
    Geodetic:
      properties:
        lat:
          type: number
          maximum: 90.0
          minimum: -90.0
          title: Lat
          description: Latitude, degrees (WGS84).
        lon:
          type: number
          maximum: 180.0
          minimum: -180.0
          title: Lon
          description: Longitude, degrees (WGS84).
        h:
          type: number
          maximum: 1000000.0
          minimum: -100000.0
          title: H
          description: Height above the WGS84 ellipsoid, metres (not sea level).
      additionalProperties: false
      type: object
      required:
      - lat
      - lon
      - h
      title: Geodetic
      description: A WGS84 geodetic position.
    GppAccuracy:
      properties:
        position:
          type: number
          title: Position
        orientation:
          type: number
          title: Orientation
      additionalProperties: false
      type: object
      required:
      - position
      - orientation
      title: GppAccuracy
      description: '68 % radii: position (metres) and orientation (degrees).'
    GppGeoPose:
      properties:
        position:
          $ref: '#/components/schemas/GppPosition'
        quaternion:
          $ref: '#/components/schemas/GppGeoPoseQuaternion'
      additionalProperties: false
      type: object
      required:
      - position
      - quaternion
      title: GppGeoPose
    GppGeoPoseQuaternion:
      properties:
        x:
          type: number
          title: X
        y:
          type: number
          title: Y
        z:
          type: number
          title: Z
        w:
          type: number
          title: W
      additionalProperties: false
      type: object
      required:
      - x
      - y
      - z
      - w
      title: GppGeoPoseQuaternion
      description: Orientation of the body frame (x forward, y left, z up) in the local ENU at ``position``; x,
        y, z, w.
    GppPosition:
      properties:
        lat:
          type: number
          maximum: 90.0
          minimum: -90.0
          title: Lat
        lon:
          type: number
          maximum: 180.0
          minimum: -180.0
          title: Lon
        h:
          type: number
          maximum: 1000000.0
          minimum: -100000.0
          title: H
      additionalProperties: false
      type: object
      required:
      - lat
      - lon
      - h
      title: GppPosition
      description: WGS84 position; ``h`` above the ellipsoid (m).
    Health:
      properties:
        status:
          type: string
          const: ok
          title: Status
      additionalProperties: false
      type: object
      required:
      - status
      title: Health
    HourBin:
      properties:
        start:
          type: number
          title: Start
        batches:
          type: integer
          title: Batches
        frames:
          type: integer
          title: Frames
        localized_ratio:
          anyOf:
          - type: number
          - type: 'null'
          title: Localized Ratio
        p50_s:
          anyOf:
          - type: number
          - type: 'null'
          title: P50 S
        p90_s:
          anyOf:
          - type: number
          - type: 'null'
          title: P90 S
        p99_s:
          anyOf:
          - type: number
          - type: 'null'
          title: P99 S
      additionalProperties: false
      type: object
      required:
      - start
      - batches
      - frames
      title: HourBin
    ImportJob:
      properties:
        job_id:
          type: string
          title: Job Id
        status:
          type: string
          enum:
          - queued
          - running
          - succeeded
          - failed
          - cancelled
          title: Status
        created_at:
          type: number
          title: Created At
        finished_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Finished At
        expires_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Expires At
        progress:
          $ref: '#/components/schemas/Progress'
        result:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Result
          description: 'Summary: ids added, skipped, failures.'
        error:
          anyOf:
          - $ref: '#/components/schemas/ProblemDetails'
          - type: 'null'
      additionalProperties: false
      type: object
      required:
      - job_id
      - status
      - created_at
      - progress
      title: ImportJob
      description: State of a Mapillary import job.
    ImportSummary:
      properties:
        job_id:
          type: string
          title: Job Id
        status:
          type: string
          title: Status
        created_at:
          type: number
          title: Created At
        finished_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Finished At
        owner:
          type: string
          title: Owner
          default: ''
        progress:
          additionalProperties: true
          type: object
          title: Progress
      additionalProperties: false
      type: object
      required:
      - job_id
      - status
      - created_at
      - progress
      title: ImportSummary
    JobAccepted:
      properties:
        job_id:
          type: string
          title: Job Id
        status:
          type: string
          enum:
          - queued
          - running
          - succeeded
          - failed
          - cancelled
          title: Status
        status_url:
          type: string
          title: Status Url
          description: Poll this URL (GET) for the result.
        result_ttl_s:
          type: number
          title: Result Ttl S
          description: How long the result is kept after the job finishes; jobs live in memory and do not survive
            a restart.
      additionalProperties: false
      type: object
      required:
      - job_id
      - status
      - status_url
      - result_ttl_s
      title: JobAccepted
      description: An accepted asynchronous job.
    LastHour:
      properties:
        window_s:
          type: number
          title: Window S
        batches:
          type: integer
          title: Batches
        frames:
          type: integer
          title: Frames
        localized_ratio:
          anyOf:
          - type: number
          - type: 'null'
          title: Localized Ratio
          description: Claimed frames / frames.
        latency_s:
          $ref: '#/components/schemas/LatencyPercentiles'
        bins:
          items:
            $ref: '#/components/schemas/HourBin'
          type: array
          title: Bins
          description: Equal time bins, oldest first.
        source:
          type: string
          title: Source
          description: Where the numbers come from (the recent-batches ring buffer).
      additionalProperties: false
      type: object
      required:
      - window_s
      - batches
      - frames
      - latency_s
      - bins
      - source
      title: LastHour
    LatLonH:
      properties:
        lat:
          type: number
          title: Lat
        lon:
          type: number
          title: Lon
        h:
          type: number
          title: H
      additionalProperties: false
      type: object
      required:
      - lat
      - lon
      - h
      title: LatLonH
    LatencyPercentiles:
      properties:
        p50:
          anyOf:
          - type: number
          - type: 'null'
          title: P50
        p90:
          anyOf:
          - type: number
          - type: 'null'
          title: P90
        p99:
          anyOf:
          - type: number
          - type: 'null'
          title: P99
      additionalProperties: false
      type: object
      title: LatencyPercentiles
    LocalizeJob:
      properties:
        job_id:
          type: string
          title: Job Id
        status:
          type: string
          enum:
          - queued
          - running
          - succeeded
          - failed
          - cancelled
          title: Status
        created_at:
          type: number
          title: Created At
          description: Unix seconds.
        finished_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Finished At
        expires_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Expires At
          description: Unix seconds after which the job is forgotten.
        result:
          anyOf:
          - $ref: '#/components/schemas/LocalizeResult'
          - type: 'null'
        error:
          anyOf:
          - $ref: '#/components/schemas/ProblemDetails'
          - type: 'null'
      additionalProperties: false
      type: object
      required:
      - job_id
      - status
      - created_at
      title: LocalizeJob
      description: State of an asynchronous localization job.
    LocalizeResult:
      properties:
        query_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Query Id
        status:
          type: string
          title: Status
          description: '``localized`` when the batch has an alignment, else the reason it has none.'
        reason:
          type: string
          title: Reason
          default: ''
        num_frames:
          type: integer
          title: Num Frames
        num_localized:
          type: integer
          title: Num Localized
          description: Frames whose status is a claim (localized or propagated).
        enu_origin:
          anyOf:
          - $ref: '#/components/schemas/EnuOrigin'
          - type: 'null'
        frames:
          items:
            $ref: '#/components/schemas/FrameOut'
          type: array
          title: Frames
        ecef_from_device:
          anyOf:
          - $ref: '#/components/schemas/Pose'
          - type: 'null'
          description: 'Device-tracking-frame-to-ECEF: what a headset applies to its whole tracking frame (x_ecef
            = R x_device + t). Null when the batch is not localized.'
        enu_from_device:
          anyOf:
          - $ref: '#/components/schemas/Pose'
          - type: 'null'
          description: Device-tracking-frame-to-ENU at ``enu_origin``. Null when not localized.
        references_used:
          items:
            $ref: '#/components/schemas/ReferenceUsed'
          type: array
          title: References Used
        timings:
          additionalProperties:
            type: number
          type: object
          title: Timings
          description: 'Seconds per stage: the pipeline''s stages plus ``decode``, ``queue``, ``references``, ``convert``
            and ``total`` (server side).'
        config_hash:
          type: string
          title: Config Hash
        config:
          additionalProperties: true
          type: object
          title: Config
          description: The pipeline configuration in force.
        versions:
          additionalProperties:
            type: string
          type: object
          title: Versions
        continuity:
          anyOf:
          - $ref: '#/components/schemas/Continuity'
          - type: 'null'
        notes:
          items:
            type: string
          type: array
          title: Notes
          description: What the client should know about how this answer was made, e.g. a candidate reference skipped
            because it was deleted or re-ingested while the batch ran.
      additionalProperties: false
      type: object
      required:
      - status
      - num_frames
      - num_localized
      - frames
      - timings
      - config_hash
      title: LocalizeResult
      description: The answer to one batch (HTTP 200 also when some or all frames are not localized).
    Operations:
      properties:
        workers:
          $ref: '#/components/schemas/Workers'
        queue:
          $ref: '#/components/schemas/Queue'
        imports:
          items:
            $ref: '#/components/schemas/ImportSummary'
          type: array
          title: Imports
          description: Import jobs held (newest first).
        config:
          additionalProperties: true
          type: object
          title: Config
          description: The pipeline config in force (as the workers report it).
        config_hash:
          type: string
          title: Config Hash
        service:
          additionalProperties: true
          type: object
          title: Service
          description: Service settings in force (no keys, no secrets).
        state_backend:
          type: string
          title: State Backend
        recent_batches:
          $ref: '#/components/schemas/RecentBuffer'
        last_hour:
          $ref: '#/components/schemas/LastHour'
      additionalProperties: false
      type: object
      required:
      - workers
      - queue
      - imports
      - config
      - config_hash
      - service
      - state_backend
      - recent_batches
      - last_hour
      title: Operations
    Pose:
      properties:
        rotation_wxyz:
          items:
            type: number
          type: array
          maxItems: 4
          minItems: 4
          title: Rotation Wxyz
          description: R as a unit quaternion [qw, qx, qy, qz] (Hamilton).
        translation:
          items:
            type: number
          type: array
          maxItems: 3
          minItems: 3
          title: Translation
          description: t in metres (x_b = R x_a + t).
      additionalProperties: false
      type: object
      required:
      - rotation_wxyz
      - translation
      title: Pose
      description: A rigid transform ``b_from_a`` (``x_b = R x_a + t``); the field holding it names ``b`` and ``a``.
    ProblemDetails:
      properties:
        type:
          type: string
          title: Type
          description: Stable URI of the error kind, https://marloc.dev/problems/<slug>.
        title:
          type: string
          title: Title
        status:
          type: integer
          title: Status
        detail:
          type: string
          title: Detail
          default: ''
        instance:
          anyOf:
          - type: string
          - type: 'null'
          title: Instance
        errors:
          anyOf:
          - items:
              additionalProperties: true
              type: object
            type: array
          - type: 'null'
          title: Errors
          description: 'Offending fields: {loc, msg}; at most the first 20.'
        errors_total:
          anyOf:
          - type: integer
          - type: 'null'
          title: Errors Total
          description: How many errors there were in all, when `errors` lists only the first 20.
        internal:
          anyOf:
          - type: string
          - type: 'null'
          title: Internal
          description: Diagnostics (exception text, a worker's message); only in answers to an admin key. Answers
            to other callers carry no file path and no exception text.
      additionalProperties: true
      type: object
      required:
      - type
      - title
      - status
      title: ProblemDetails
      description: RFC 9457 problem details (``application/problem+json``).
    Progress:
      properties:
        done:
          type: integer
          title: Done
          default: 0
        total:
          anyOf:
          - type: integer
          - type: 'null'
          title: Total
        failed:
          type: integer
          title: Failed
          default: 0
        message:
          type: string
          title: Message
          default: ''
      additionalProperties: false
      type: object
      title: Progress
    Queue:
      properties:
        depth:
          type: integer
          title: Depth
          description: Batches waiting for a worker.
        capacity:
          type: integer
          title: Capacity
      additionalProperties: false
      type: object
      required:
      - depth
      - capacity
      title: Queue
    Readiness:
      properties:
        ready:
          type: boolean
          title: Ready
        workers:
          items:
            additionalProperties: true
            type: object
          type: array
          title: Workers
          description: 'Per worker: ready, busy, last_error (its text only for an admin key; else whether there
            was one).'
        cache_open:
          type: boolean
          title: Cache Open
        cache_error:
          anyOf:
          - type: string
          - type: 'null'
          title: Cache Error
          description: Why the cache cannot be read (its text only for an admin key).
        references:
          anyOf:
          - type: integer
          - type: 'null'
          title: References
        auth:
          type: string
          enum:
          - api-keys
          - none (development mode, loopback only)
          title: Auth
      additionalProperties: false
      type: object
      required:
      - ready
      - workers
      - cache_open
      - auth
      title: Readiness
    RecentBuffer:
      properties:
        count:
          type: integer
          title: Count
        maxlen:
          type: integer
          title: Maxlen
      additionalProperties: false
      type: object
      required:
      - count
      - maxlen
      title: RecentBuffer
    ReferenceList:
      properties:
        references:
          items:
            $ref: '#/components/schemas/ReferenceOut'
          type: array
          title: References
        count:
          type: integer
          title: Count
          description: References in this page.
        limit:
          type: integer
          title: Limit
        offset:
          type: integer
          title: Offset
      additionalProperties: false
      type: object
      required:
      - references
      - count
      - limit
      - offset
      title: ReferenceList
    ReferenceOut:
      properties:
        id:
          type: string
          title: Id
        source:
          type: string
          title: Source
        source_id:
          type: string
          title: Source Id
        captured_at_ms:
          anyOf:
          - type: integer
          - type: 'null'
          title: Captured At Ms
        camera:
          additionalProperties: true
          type: object
          title: Camera
        position:
          additionalProperties: true
          type: object
          title: Position
        orientation:
          additionalProperties: true
          type: object
          title: Orientation
        ecef_from_cam:
          additionalProperties: true
          type: object
          title: Ecef From Cam
        image:
          additionalProperties: true
          type: object
          title: Image
        features:
          additionalProperties: true
          type: object
          title: Features
        attribution:
          additionalProperties: true
          type: object
          title: Attribution
        extra:
          additionalProperties: true
          type: object
          title: Extra
        created_at:
          type: number
          title: Created At
        updated_at:
          type: number
          title: Updated At
      additionalProperties: true
      type: object
      required:
      - id
      - source
      - source_id
      - camera
      - position
      - orientation
      - ecef_from_cam
      - image
      - features
      - attribution
      - extra
      - created_at
      - updated_at
      title: ReferenceOut
      description: 'A stored reference. ``ecef_from_cam``: x_ecef = R x_cam + t (t = camera centre), OpenCV camera
        axes;

        ``orientation.q_enu_from_cam``: [qw, qx, qy, qz] camera to local ENU at the camera centre.'
    ReferenceUsed:
      properties:
        ref_id:
          type: string
          title: Ref Id
        num_inliers:
          type: integer
          title: Num Inliers
        position:
          anyOf:
          - $ref: '#/components/schemas/Geodetic'
          - type: 'null'
          description: Camera centre of the reference.
        attribution:
          additionalProperties: true
          type: object
          title: Attribution
          description: Creator / licence / source, shown where the licence asks for it.
      additionalProperties: false
      type: object
      required:
      - ref_id
      - num_inliers
      title: ReferenceUsed
      description: A reference image that supported the answer.
    SourceCount:
      properties:
        source:
          type: string
          title: Source
        count:
          type: integer
          title: Count
      additionalProperties: false
      type: object
      required:
      - source
      - count
      title: SourceCount
    Tiles:
      properties:
        template:
          type: string
          title: Template
          description: Slippy-map URL template with {z}, {x}, {y} (MARLOC_CONSOLE_TILE_URL).
        attribution:
          type: string
          title: Attribution
          default: ''
        max_zoom:
          type: integer
          title: Max Zoom
          default: 19
      additionalProperties: false
      type: object
      required:
      - template
      title: Tiles
    TrafficList:
      properties:
        maxlen:
          type: integer
          title: Maxlen
          description: Capacity of the ring buffer (MARLOC_RECENT_BATCHES).
        count:
          type: integer
          title: Count
        batches:
          items:
            $ref: '#/components/schemas/BatchSummary'
          type: array
          title: Batches
      additionalProperties: false
      type: object
      required:
      - maxlen
      - count
      - batches
      title: TrafficList
    Workers:
      properties:
        configured:
          type: integer
          title: Configured
        alive:
          type: integer
          title: Alive
          description: Workers that have loaded their models and are ready.
        busy:
          type: integer
          title: Busy
        restarts:
          type: integer
          title: Restarts
          default: 0
      additionalProperties: false
      type: object
      required:
      - configured
      - alive
      - busy
      title: Workers
    CameraIn:
      additionalProperties: false
      description: 'Intrinsics of one image, COLMAP model names and parameter orders; pixel (0, 0) is the top-left
        pixel

        centre.


        Supported models: SIMPLE_PINHOLE (f, cx, cy), PINHOLE (fx, fy, cx, cy), SIMPLE_RADIAL (f, cx, cy, k),

        RADIAL (f, cx, cy, k1, k2), OPENCV (fx, fy, cx, cy, k1, k2, p1, p2). Fisheye and spherical models are

        rejected with 422 ``invalid-camera``.'
      properties:
        model:
          description: COLMAP camera model name, e.g. PINHOLE.
          maxLength: 64
          minLength: 1
          title: Model
          type: string
        width:
          description: Image width in pixels; must equal the decoded image's.
          exclusiveMinimum: 0
          maximum: 100000
          title: Width
          type: integer
        height:
          description: Image height in pixels; must equal the decoded image's.
          exclusiveMinimum: 0
          maximum: 100000
          title: Height
          type: integer
        params:
          description: Model parameters, COLMAP order.
          items:
            type: number
          maxItems: 16
          minItems: 1
          title: Params
          type: array
      required:
      - model
      - width
      - height
      - params
      title: CameraIn
      type: object
    FrameIn:
      additionalProperties: false
      description: One posed query frame. Exactly one of ``image_base64`` / ``image_part`` carries the encoded image.
      properties:
        image_id:
          description: Name of the frame, unique in the batch.
          maxLength: 256
          minLength: 1
          title: Image Id
          type: string
        image_base64:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: The encoded image (JPEG/PNG/...), base64 (JSON requests).
          title: Image Base64
        image_part:
          anyOf:
          - maxLength: 256
            type: string
          - type: 'null'
          default: null
          description: Name of the multipart part holding the encoded image (multipart requests).
          title: Image Part
        camera:
          $ref: '#/components/schemas/CameraIn'
        device_from_cam:
          $ref: '#/components/schemas/Pose'
          description: 'Camera-to-device pose from the device''s VIO: x_device = R x_cam + t, so t is the camera
            centre in the device tracking frame; OpenCV camera axes (x right, y down, z forward).'
        timestamp:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          description: Capture time, seconds (any epoch, same for the whole batch).
          title: Timestamp
        sensor_id:
          anyOf:
          - maxLength: 128
            type: string
          - type: 'null'
          default: null
          description: Camera id within a rig; frames of one instant share a timestamp.
          title: Sensor Id
      required:
      - image_id
      - camera
      - device_from_cam
      title: FrameIn
      type: object
    GeoPoseRequest:
      description: 'A GPP request (``GeoPoseReq``): one camera image, optional geolocation and prior poses.'
      properties:
        id:
          anyOf:
          - maxLength: 256
            type: string
          - exclusiveMaximum: 9223372036854775808
            minimum: -9223372036854775808
            type: integer
          description: Request id (at most 256 characters, or a 64-bit integer), echoed in the answer.
          title: Id
        timestamp:
          anyOf:
          - type: number
          - type: string
          - type: 'null'
          default: null
          description: Milliseconds since the Unix epoch.
          title: Timestamp
        type:
          default: geopose
          maxLength: 64
          title: Type
          type: string
        sensors:
          items:
            $ref: '#/components/schemas/GppSensor'
          maxItems: 16
          title: Sensors
          type: array
        sensorReadings:
          anyOf:
          - $ref: '#/components/schemas/GppSensorReadings'
          - items:
              $ref: '#/components/schemas/GppReadingV1'
            maxItems: 64
            type: array
          title: Sensorreadings
        priorPoses:
          items:
            $ref: '#/components/schemas/GppPriorPose'
          maxItems: 64
          title: Priorposes
          type: array
      required:
      - id
      - sensorReadings
      title: GeoPoseRequest
      type: object
    GeolocationPrior:
      additionalProperties: false
      description: 'A position prior from the device (GNSS, previous fix): used to choose reference images.'
      properties:
        lat:
          description: Latitude, degrees (WGS84).
          maximum: 90
          minimum: -90
          title: Lat
          type: number
        lon:
          description: Longitude, degrees (WGS84).
          maximum: 180
          minimum: -180
          title: Lon
          type: number
        h:
          anyOf:
          - maximum: 1000000.0
            minimum: -100000.0
            type: number
          - type: 'null'
          default: null
          description: Height above the ellipsoid, m.
          title: H
        horizontal_accuracy_m:
          description: Horizontal accuracy (68 % radius), metres; the reference search radius is 3 x this, within
            the server's [prior_min_radius_m, prior_max_radius_m] (default 100 m - 5 km).
          exclusiveMinimum: 0
          maximum: 1000000.0
          title: Horizontal Accuracy M
          type: number
      required:
      - lat
      - lon
      - horizontal_accuracy_m
      title: GeolocationPrior
      type: object
    GppCameraParams:
      description: 'Camera intrinsics: COLMAP model name and its parameters in COLMAP order (pixels).'
      properties:
        model:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: COLMAP camera model, e.g. PINHOLE, SIMPLE_RADIAL, OPENCV.
          title: Model
        modelParams:
          description: The model's parameters.
          items:
            type: number
          maxItems: 16
          title: Modelparams
          type: array
      title: GppCameraParams
      type: object
    GppCameraReading:
      description: One camera image.
      properties:
        sensorId:
          anyOf:
          - maxLength: 256
            type: string
          - type: 'null'
          default: null
          title: Sensorid
        timestamp:
          anyOf:
          - type: number
          - type: string
          - type: 'null'
          default: null
          title: Timestamp
        sequenceNumber:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          title: Sequencenumber
        imageFormat:
          description: 'JPG, RGBA32 or GRAY8 (bytes are also sniffed: PNG/JPEG).'
          maxLength: 32
          title: Imageformat
          type: string
        size:
          description: '[width, height] in pixels.'
          items:
            type: integer
          maxItems: 2
          minItems: 2
          title: Size
          type: array
        imageBytes:
          description: base64 of the image file (JPG / PNG) or of the raw pixels.
          title: Imagebytes
          type: string
        imageOrientation:
          anyOf:
          - $ref: '#/components/schemas/GppImageOrientation'
          - type: 'null'
          default: null
        params:
          anyOf:
          - $ref: '#/components/schemas/GppCameraParams'
          - type: 'null'
          default: null
      required:
      - imageFormat
      - size
      - imageBytes
      title: GppCameraReading
      type: object
    GppGeolocationReading:
      description: A GNSS fix (W3C geolocation sensor fields); ``accuracy`` <= 0 means unknown.
      properties:
        sensorId:
          anyOf:
          - maxLength: 256
            type: string
          - type: 'null'
          default: null
          title: Sensorid
        timestamp:
          anyOf:
          - type: number
          - type: string
          - type: 'null'
          default: null
          title: Timestamp
        latitude:
          maximum: 90
          minimum: -90
          title: Latitude
          type: number
        longitude:
          maximum: 180
          minimum: -180
          title: Longitude
          type: number
        altitude:
          anyOf:
          - maximum: 1000000.0
            minimum: -100000.0
            type: number
          - type: 'null'
          default: null
          title: Altitude
        accuracy:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          description: Horizontal accuracy (m); <= 0 = unknown.
          title: Accuracy
        altitudeAccuracy:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          title: Altitudeaccuracy
        heading:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          title: Heading
        speed:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          title: Speed
      required:
      - latitude
      - longitude
      title: GppGeolocationReading
      type: object
    GppImageOrientation:
      properties:
        mirrored:
          default: false
          title: Mirrored
          type: boolean
        rotation:
          default: 0.0
          title: Rotation
          type: number
      title: GppImageOrientation
      type: object
    GppPriorPose:
      description: A previous answer sent back as a prior (its ``geopose.position`` and ``accuracy.position`` are
        used).
      properties:
        geopose:
          $ref: '#/components/schemas/GppGeoPose'
        accuracy:
          anyOf:
          - $ref: '#/components/schemas/GppAccuracy'
          - type: 'null'
          default: null
      required:
      - geopose
      title: GppPriorPose
      type: object
    GppQuaternion:
      description: A quaternion, order x, y, z, w.
      properties:
        x:
          title: X
          type: number
        y:
          title: Y
          type: number
        z:
          title: Z
          type: number
        w:
          title: W
          type: number
      required:
      - x
      - y
      - z
      - w
      title: GppQuaternion
      type: object
    GppReadingV1:
      description: 'The protocol text''s form: one entry of the ``sensorReadings`` list (the reading under ``reading``).'
      properties:
        sensorId:
          anyOf:
          - maxLength: 256
            type: string
          - type: 'null'
          default: null
          title: Sensorid
        timestamp:
          anyOf:
          - type: number
          - type: string
          - type: 'null'
          default: null
          title: Timestamp
        reading:
          additionalProperties: true
          maxProperties: 32
          title: Reading
          type: object
      title: GppReadingV1
      type: object
    GppSensor:
      description: A sensor of the request; camera sensors may sit on a rig.
      properties:
        id:
          maxLength: 256
          title: Id
          type: string
        type:
          description: camera, geolocation, wifi, bluetooth, accelerometer, ...
          maxLength: 64
          title: Type
          type: string
        rigIdentifier:
          anyOf:
          - maxLength: 256
            type: string
          - type: 'null'
          default: null
          title: Rigidentifier
        rigRotation:
          anyOf:
          - $ref: '#/components/schemas/GppQuaternion'
          - type: 'null'
          default: null
          description: Orientation of this camera in the rig frame (rig_from_cam, x y z w); all zeros = none.
        rigTranslation:
          anyOf:
          - $ref: '#/components/schemas/GppVector3'
          - items:
              type: number
            maxItems: 3
            type: array
          - type: 'null'
          default: null
          description: Position of this camera in the rig frame (metres), {x, y, z} or [x, y, z].
          title: Rigtranslation
        params:
          anyOf:
          - $ref: '#/components/schemas/GppCameraParams'
          - type: 'null'
          default: null
      required:
      - id
      - type
      title: GppSensor
      type: object
    GppSensorReadings:
      description: The libraries' form of ``sensorReadings``.
      properties:
        cameraReadings:
          items:
            $ref: '#/components/schemas/GppCameraReading'
          maxItems: 64
          title: Camerareadings
          type: array
        geolocationReadings:
          items:
            $ref: '#/components/schemas/GppGeolocationReading'
          maxItems: 64
          title: Geolocationreadings
          type: array
        geoLocationReadings:
          description: The JavaScript library's spelling.
          items:
            $ref: '#/components/schemas/GppGeolocationReading'
          maxItems: 64
          title: Geolocationreadings
          type: array
      title: GppSensorReadings
      type: object
    GppVector3:
      properties:
        x:
          title: X
          type: number
        y:
          title: Y
          type: number
        z:
          title: Z
          type: number
      required:
      - x
      - y
      - z
      title: GppVector3
      type: object
    LocalizeRequest:
      additionalProperties: false
      description: A batch of posed query frames of one device, in time order, all in one device tracking frame.
      examples:
      - device_id: example-device
        frames:
        - camera:
            height: 24
            model: PINHOLE
            params:
            - 30.0
            - 30.0
            - 16.0
            - 12.0
            width: 32
          device_from_cam:
            rotation_wxyz:
            - 1.0
            - 0.0
            - 0.0
            - 0.0
            translation:
            - 0.0
            - 0.0
            - 0.0
          image_base64: iVBORw0KGgoAAAANSUhEUgAAACAAAAAYCAAAAAC+OKDoAAAAqUlEQVQoFQXBAQEAAACCoPg/2sCSJEmSJEmSJEmSJEksSZIkSZIkSZIkSZLEkiRJkiRJkiRJkiRJLEmSJEmSJEmSJEmSxJIkSZIkSZIkSZIkSSxJkiRJkiRJkiRJksSSJEmSJEmSJEmSJEksSZIkSZIkSZIkSZLEkiRJkiRJkiRJkiRJLEmSJEmSJEmSJEmSxJIkSZIkSZIkSZIkSSxJkiRJkiRJkiRJkuQ4goAco1x5IwAAAABJRU5ErkJggg==
          image_id: frame-0
          timestamp: 0.0
        query_id: example
      properties:
        frames:
          description: The frames, at most 32 (a server may set a lower max_frames).
          items:
            $ref: '#/components/schemas/FrameIn'
          maxItems: 32
          minItems: 1
          title: Frames
          type: array
        prior:
          anyOf:
          - $ref: '#/components/schemas/GeolocationPrior'
          - type: 'null'
          default: null
        vio_noise:
          anyOf:
          - $ref: '#/components/schemas/VioNoise'
          - type: 'null'
          default: null
        device_id:
          anyOf:
          - maxLength: 128
            type: string
          - type: 'null'
          default: null
          description: Stable id of the device session; batches naming the same id (and the same tracking frame)
            may use continuity (a position prior from the previous answer).
          title: Device Id
        session_id:
          anyOf:
          - maxLength: 128
            type: string
          - type: 'null'
          default: null
          description: Free-form client session id.
          title: Session Id
        query_id:
          anyOf:
          - maxLength: 256
            type: string
          - type: 'null'
          default: null
          description: Name of the batch, echoed back.
          title: Query Id
        enu_origin:
          anyOf:
          - $ref: '#/components/schemas/Geodetic'
          - type: 'null'
          default: null
          description: 'Origin of the ENU frame used by the ``enu_from_*`` answers. Default: the position of the
            reference image with most inliers.'
      required:
      - frames
      title: LocalizeRequest
      type: object
    ReferenceAttribution:
      additionalProperties: false
      description: Attribution returned with every result that uses the reference.
      properties:
        creator:
          anyOf:
          - maxLength: 2000
            type: string
          - type: 'null'
          default: null
          title: Creator
        creator_id:
          anyOf:
          - maxLength: 2000
            type: string
          - type: 'null'
          default: null
          title: Creator Id
        license:
          anyOf:
          - maxLength: 2000
            type: string
          - type: 'null'
          default: null
          title: License
        url:
          anyOf:
          - maxLength: 2000
            type: string
          - type: 'null'
          default: null
          title: Url
        title:
          anyOf:
          - maxLength: 2000
            type: string
          - type: 'null'
          default: null
          title: Title
        notes:
          anyOf:
          - maxLength: 2000
            type: string
          - type: 'null'
          default: null
          title: Notes
      title: ReferenceAttribution
      type: object
    ReferenceOrientation:
      additionalProperties: false
      description: Orientation of the reference camera; give exactly one field.
      properties:
        q_enu_from_cam:
          anyOf:
          - items:
              type: number
            maxItems: 4
            minItems: 4
            type: array
          - type: 'null'
          default: null
          description: '[qw, qx, qy, qz]: OpenCV camera axes (x right, y down, z forward) to the local ENU at the
            camera centre.'
          title: Q Enu From Cam
        q_cam_from_enu:
          anyOf:
          - items:
              type: number
            maxItems: 4
            minItems: 4
            type: array
          - type: 'null'
          default: null
          description: '[qw, qx, qy, qz], the inverse of q_enu_from_cam.'
          title: Q Cam From Enu
        rotvec_cam_from_enu:
          anyOf:
          - items:
              type: number
            maxItems: 3
            minItems: 3
            type: array
          - type: 'null'
          default: null
          description: Axis-angle (radians) ENU to camera, as Mapillary's computed_rotation.
          title: Rotvec Cam From Enu
        q_eus_from_glcam:
          anyOf:
          - items:
              type: number
            maxItems: 4
            minItems: 4
            type: array
          - type: 'null'
          default: null
          description: '[qw, qx, qy, qz] ARCore Geospatial style: OpenGL camera axes (x right, y up, -z forward)
            to East-Up-South at the camera centre.'
          title: Q Eus From Glcam
      title: ReferenceOrientation
      type: object
    ReferencePosition:
      additionalProperties: false
      properties:
        lat:
          description: Camera centre latitude, degrees (WGS84).
          maximum: 90
          minimum: -90
          title: Lat
          type: number
        lon:
          description: Camera centre longitude, degrees (WGS84).
          maximum: 180
          minimum: -180
          title: Lon
          type: number
        h:
          description: 'Camera centre height, metres (datum: height_datum).'
          maximum: 100000.0
          minimum: -100000.0
          title: H
          type: number
        height_datum:
          default: ellipsoid
          description: '``ellipsoid``: above WGS84; ``unknown``: undocumented datum, used as is.'
          enum:
          - ellipsoid
          - unknown
          title: Height Datum
          type: string
      required:
      - lat
      - lon
      - h
      title: ReferencePosition
      type: object
    ReferenceUpload:
      additionalProperties: false
      description: 'One posed, geo-registered reference image (the cache''s upload metadata). The image travels
        as

        ``image_base64`` (JSON), as the multipart part ``image`` (single upload) or as the part named by

        ``image_part`` (multipart batch upload). The image''s pixel size must equal the camera''s.'
      properties:
        source_id:
          anyOf:
          - maxLength: 512
            minLength: 1
            type: string
          - type: 'null'
          default: null
          description: 'The uploader''s stable id of the image (default: sha256 of the image); re-uploading the
            same source_id updates the same reference.'
          title: Source Id
        captured_at:
          anyOf:
          - type: integer
          - type: string
          - type: 'null'
          default: null
          description: 'Capture time: Unix milliseconds or ISO 8601 with a timezone.'
          title: Captured At
        position:
          $ref: '#/components/schemas/ReferencePosition'
        orientation:
          $ref: '#/components/schemas/ReferenceOrientation'
        camera:
          $ref: '#/components/schemas/CameraIn'
          description: Intrinsics of the uploaded image as stored.
        attribution:
          anyOf:
          - $ref: '#/components/schemas/ReferenceAttribution'
          - type: 'null'
          default: null
        extra:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          default: null
          description: Free JSON kept verbatim.
          title: Extra
        image_base64:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: The encoded JPEG/PNG image (JSON uploads).
          title: Image Base64
        image_part:
          anyOf:
          - maxLength: 256
            type: string
          - type: 'null'
          default: null
          description: 'Multipart batch uploads: the part holding this image.'
          title: Image Part
      required:
      - position
      - orientation
      - camera
      title: ReferenceUpload
      type: object
    VioNoise:
      additionalProperties: false
      description: The device's VIO noise per frame-to-frame step (1 sigma per axis).
      properties:
        trans_frac_per_step:
          description: Translation noise, fraction of the step.
          maximum: 1
          minimum: 0
          title: Trans Frac Per Step
          type: number
        rot_deg_per_step:
          description: Rotation noise, degrees per step.
          maximum: 45
          minimum: 0
          title: Rot Deg Per Step
          type: number
      required:
      - trans_frac_per_step
      - rot_deg_per_step
      title: VioNoise
      type: object
  securitySchemes:
    apiKey:
      type: http
      description: '`Authorization: Bearer <key>`. Admin keys (MARLOC_ADMIN_API_KEYS) may use every endpoint; client
        keys (MARLOC_CLIENT_API_KEYS) may only localize.'
      scheme: bearer
